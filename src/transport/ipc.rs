//! iceoryx2 services (same-host shared memory): a trainer publishes the scene and views,
//! `anygs2mesh serve` subscribes, and the mesh goes out as region updates after every view.
//!
//! Services for a base name `N` (byte layout and protocol: `schemas/README.md`):
//! `N/scene`, `N/views`, `N/mesh` (publish-subscribe of `[u8]` with a [`FrameHeader`] user
//! header), `N/progress` and `N/heartbeat` (`u64`), and `N/events` (event ids
//! [`EVENT_SCENE`] .. [`EVENT_FINAL_MESH`]). Scene and view streams are lossless (no safe
//! overflow, the publisher waits for slow subscribers, credit flow control on views
//! processed); the mesh stream drops the oldest updates of a client that falls behind
//! (it asks for a keyframe), so a slow viewer never stalls reconstruction.

use crate::camera::Camera;
use crate::error::{Error, Result};
use crate::fusion::Mesh;
use crate::fusion::regions::{DeltaKind, RegionKey, RegionMeshes};
use crate::scene::GaussianScene;
use crate::stream::Input;
use crate::stream::ViewFrame;
use crate::stream::pipeline::{MeshNeed, MeshUpdate};
use core::time::Duration;
use iceoryx2::prelude::*;
use std::sync::atomic::{AtomicBool, Ordering};

/// `"AG2M"` in little-endian byte order.
pub const MAGIC: u32 = u32::from_le_bytes(*b"AG2M");
/// Wire format version.
pub const VERSION: u16 = 1;
pub const KIND_SCENE: u16 = 1;
pub const KIND_VIEW: u16 = 2;
/// A whole-mesh snapshot (retired from `N/mesh`, which carries [`KIND_MESH_REGIONS`];
/// kept for decoding older captures).
pub const KIND_MESH: u16 = 3;
/// Mesh regions: a delta after a view, or a keyframe holding every region.
pub const KIND_MESH_REGIONS: u16 = 4;
/// `aux` bits of a [`KIND_MESH_REGIONS`] sample.
pub const MESH_KEYFRAME: u32 = 1;
pub const MESH_FINAL: u32 = 2;
/// View planes present in the payload (bit set), in this order.
pub const PLANE_RGB8: u32 = 1;
pub const PLANE_DEPTH_F32: u32 = 2;
pub const EVENT_SCENE: usize = 1;
pub const EVENT_VIEW: usize = 2;
pub const EVENT_MESH: usize = 3;
pub const EVENT_END: usize = 4;
/// Sent by `serve` once every view that came before an [`EVENT_END`] has been processed
/// (integrated or rejected); the final mesh update follows ([`EVENT_FINAL_MESH`]).
pub const EVENT_END_ACK: usize = 5;
/// A client asks the mesh publisher for a keyframe (every region) on `N/mesh`.
pub const EVENT_KEYFRAME_REQUEST: usize = 6;
/// The mesh publisher sent the final update (flag [`MESH_FINAL`]).
pub const EVENT_FINAL_MESH: usize = 7;
/// `serve` publishes `N/heartbeat` this often; a publisher that hears none for
/// [`HEARTBEAT_TIMEOUT`] gives up with an error instead of waiting.
pub const HEARTBEAT_PERIOD: Duration = Duration::from_millis(200);
pub const HEARTBEAT_TIMEOUT: Duration = Duration::from_secs(3);
/// The mesh publisher sends a keyframe after every this many updates (late joiners that
/// cannot send a request).
pub const KEYFRAME_EVERY: u64 = 16;
/// Views a publisher keeps in flight before it waits for `serve` to take them (credit
/// flow control on `N/progress`: iceoryx2 0.10 drops samples silently when a lossless
/// publisher outruns its subscriber by more than the subscriber's buffer).
pub const WINDOW: u64 = 4;
/// After a publisher's end of stream, `serve` waits at most this long without progress
/// for the views it took to be processed before it acknowledges the end.
pub const END_WAIT: Duration = Duration::from_secs(5);
/// Payloads above this are rejected.
pub const MAX_PAYLOAD: u64 = 1 << 30;

/// The fixed header in front of every payload (112 bytes, C layout, little endian).
#[derive(Debug, Clone, Copy, Default, PartialEq, ZeroCopySend)]
#[repr(C)]
#[type_name("anygs2mesh.FrameHeader")]
pub struct FrameHeader {
    pub magic: u32,
    pub version: u16,
    pub kind: u16,
    pub sequence: u64,
    /// Payload bytes that follow.
    pub payload_len: u64,
    /// View: image size; mesh and scene: 0.
    pub width: u32,
    pub height: u32,
    /// View: fx, fy, cx, cy in pixels (+0.5 pixel-centre convention).
    pub intrinsics: [f32; 4],
    /// View: world-to-camera `[R | t]`, row-major 3x4, OpenCV axes.
    pub world_to_camera: [f32; 12],
    /// View: `PLANE_*` bits.
    pub planes: u32,
    /// Scene: Gaussians; mesh: vertices.
    pub count: u32,
    /// Scene: SH degree; mesh: triangles.
    pub aux: u32,
    pub reserved: u32,
}

type Service = iceoryx2::service::port_factory::publish_subscribe::PortFactory<ipc::Service, [u8], FrameHeader>;

/// A node with an optional isolation prefix (`ANYGS2MESH_IPC_PREFIX`, used by tests).
pub fn make_node(name: &str) -> Result<Node<ipc::Service>> {
    set_log_level(LogLevel::Error);
    let mut cfg = Config::default();
    if let Ok(prefix) = std::env::var("ANYGS2MESH_IPC_PREFIX") {
        cfg.global.prefix = FileName::new(prefix.as_bytes()).map_err(|e| Error::Config(format!("ANYGS2MESH_IPC_PREFIX: {e:?}")))?;
    }
    let node = NodeBuilder::new()
        .name(&name.try_into().map_err(|e| Error::Config(format!("node name '{name}': {e:?}")))?)
        .config(&cfg)
        .create::<ipc::Service>()
        .map_err(|e| Error::Transport { transport: "iceoryx2", what: "node".into(), message: format!("cannot create: {e:?}") })?;
    // Remove what crashed publishers left behind, so a restarted trainer can reconnect.
    let _ = node.try_cleanup_dead_nodes();
    Ok(node)
}

fn ipc_err(what: &str) -> impl Fn(&dyn std::fmt::Debug) -> Error + '_ {
    move |e| Error::Transport { transport: "iceoryx2", what: what.to_string(), message: format!("{e:?}") }
}

#[derive(Clone, Copy, PartialEq)]
enum Stream {
    Lossless,
    /// Mesh updates: a slow client loses the oldest (it sees the gap in the update
    /// numbers and asks for a keyframe); reconstruction never waits for it.
    Updates,
}

fn service(node: &Node<ipc::Service>, name: &str, stream: Stream) -> Result<Service> {
    let sn: ServiceName = name.try_into().map_err(|e| Error::Config(format!("service name '{name}': {e:?}")))?;
    let b = node.service_builder(&sn).publish_subscribe::<[u8]>().user_header::<FrameHeader>();
    let b = match stream {
        Stream::Lossless => b.enable_safe_overflow(false).subscriber_max_buffer_size(8).history_size(if name.ends_with("/scene") { 1 } else { 0 }),
        Stream::Updates => b.enable_safe_overflow(true).subscriber_max_buffer_size(64).history_size(0),
    };
    b.max_publishers(4).max_subscribers(8).open_or_create().map_err(|e| ipc_err(&format!("service '{name}'"))(&e))
}

fn events(node: &Node<ipc::Service>, base: &str) -> Result<iceoryx2::service::port_factory::event::PortFactory<ipc::Service>> {
    let name = format!("{base}/events");
    let sn: ServiceName = name.as_str().try_into().map_err(|e| Error::Config(format!("service name '{name}': {e:?}")))?;
    node.service_builder(&sn).event().max_notifiers(8).max_listeners(8).open_or_create().map_err(|e| ipc_err("event service")(&e))
}

type ProgressService = iceoryx2::service::port_factory::publish_subscribe::PortFactory<ipc::Service, u64, ()>;

/// `N/progress`: the number of views `serve` has processed so far (newest value wins).
fn progress_service(node: &Node<ipc::Service>, base: &str) -> Result<ProgressService> {
    counter_service(node, &format!("{base}/progress"))
}

/// `N/heartbeat`: milliseconds since `serve` started, every [`HEARTBEAT_PERIOD`].
fn heartbeat_service(node: &Node<ipc::Service>, base: &str) -> Result<ProgressService> {
    counter_service(node, &format!("{base}/heartbeat"))
}

fn counter_service(node: &Node<ipc::Service>, name: &str) -> Result<ProgressService> {
    let sn: ServiceName = name.try_into().map_err(|e| Error::Config(format!("service name '{name}': {e:?}")))?;
    node.service_builder(&sn)
        .publish_subscribe::<u64>()
        .enable_safe_overflow(true)
        .subscriber_max_buffer_size(2)
        .history_size(1)
        .max_publishers(4)
        .max_subscribers(8)
        .open_or_create()
        .map_err(|e| ipc_err(&format!("service '{name}'"))(&e))
}

// Payloads are little endian; on such hosts they are plain memory copies.
const _: () = assert!(cfg!(target_endian = "little"), "the wire formats assume a little-endian host");

fn f32s(v: impl IntoIterator<Item = f32>) -> Vec<u8> {
    v.into_iter().flat_map(|x| x.to_le_bytes()).collect()
}

/// The header and payload of a scene.
pub fn encode_scene(s: &GaussianScene, sequence: u64) -> (FrameHeader, Vec<u8>) {
    let mut p = f32s(s.means.iter().flat_map(|m| m.to_array()));
    p.extend(f32s(s.scales.iter().flat_map(|m| m.to_array())));
    p.extend(f32s(s.rotations.iter().flat_map(|q| [q.w, q.x, q.y, q.z])));
    p.extend(f32s(s.opacities.iter().copied()));
    p.extend(f32s(s.sh.iter().flatten().copied()));
    let h = FrameHeader {
        magic: MAGIC,
        version: VERSION,
        kind: KIND_SCENE,
        sequence,
        payload_len: p.len() as u64,
        count: s.len() as u32,
        aux: s.sh_degree,
        ..Default::default()
    };
    (h, p)
}

/// The header and payload of a view (with its priors' RGB and depth when present).
pub fn encode_view(v: &ViewFrame) -> (FrameHeader, Vec<u8>) {
    let c = &v.camera;
    let (mut planes, mut p) = (0, vec![]);
    if let Some(pr) = &v.priors {
        planes = PLANE_RGB8 | PLANE_DEPTH_F32;
        p.extend(pr.rgb_u8());
        p.extend(f32s(pr.masked_depth(crate::render::DepthChoice::Median)));
    }
    let h = FrameHeader {
        magic: MAGIC,
        version: VERSION,
        kind: KIND_VIEW,
        sequence: v.sequence,
        payload_len: p.len() as u64,
        width: c.width,
        height: c.height,
        intrinsics: [c.fx, c.fy, c.cx, c.cy],
        world_to_camera: c.world_to_camera_3x4(),
        planes,
        ..Default::default()
    };
    (h, p)
}

/// The header and payload of a mesh snapshot: positions f32x3, colours u8x3, indices u32x3.
pub fn encode_mesh(m: &Mesh, sequence: u64) -> (FrameHeader, Vec<u8>) {
    let mut p = Vec::with_capacity(15 * m.positions.len() + 12 * m.triangles.len());
    p.extend_from_slice(bytemuck::cast_slice::<glam::Vec3, u8>(&m.positions));
    p.extend(m.colors.iter().flat_map(|c| c.map(|v| (v.clamp(0.0, 1.0) * 255.0).round() as u8)));
    p.extend_from_slice(bytemuck::cast_slice::<[u32; 3], u8>(&m.triangles));
    let h = FrameHeader {
        magic: MAGIC,
        version: VERSION,
        kind: KIND_MESH,
        sequence,
        payload_len: p.len() as u64,
        count: m.positions.len() as u32,
        aux: m.triangles.len() as u32,
        ..Default::default()
    };
    (h, p)
}

fn check_header(h: &FrameHeader, payload: &[u8], kind: u16) -> std::result::Result<(), String> {
    if h.magic != MAGIC {
        return Err(format!("wrong magic 0x{:08x} (expected 0x{MAGIC:08x} 'AG2M')", h.magic));
    }
    if h.version != VERSION {
        return Err(format!("unknown wire version {} (this build speaks {VERSION})", h.version));
    }
    if h.kind != kind {
        return Err(format!("kind {} on a stream of kind {kind}", h.kind));
    }
    if h.payload_len > MAX_PAYLOAD {
        return Err(format!("payload_len {} exceeds the {} byte limit", h.payload_len, MAX_PAYLOAD));
    }
    if h.payload_len != payload.len() as u64 {
        return Err(format!("payload_len {} but {} payload bytes arrived", h.payload_len, payload.len()));
    }
    Ok(())
}

fn floats(b: &[u8]) -> Vec<f32> {
    b.chunks_exact(4).map(|c| f32::from_le_bytes(c.try_into().unwrap())).collect()
}

/// Validates and decodes a scene sample.
pub fn decode_scene(h: &FrameHeader, payload: &[u8]) -> std::result::Result<GaussianScene, String> {
    check_header(h, payload, KIND_SCENE)?;
    let n = h.count as usize;
    if h.aux > 3 {
        return Err(format!("sh degree {} (at most 3)", h.aux));
    }
    let k = crate::scene::sh::coeffs_for_degree(h.aux);
    let need = n * 4 * (3 + 3 + 4 + 1 + 3 * k);
    if payload.len() != need {
        return Err(format!("{n} Gaussians with SH degree {} need {need} payload bytes, got {}", h.aux, payload.len()));
    }
    let f = floats(payload);
    let (m, rest) = f.split_at(3 * n);
    let (s, rest) = rest.split_at(3 * n);
    let (r, rest) = rest.split_at(4 * n);
    let (o, shv) = rest.split_at(n);
    let raw = crate::scene::RawGaussians::from_flat(m, s, r, o, shv, h.aux, ["means", "scales", "rotations", "opacities", "sh"]);
    raw.into_scene(std::path::Path::new("iceoryx2 scene"), crate::scene::InvalidPolicy::Reject, &mut Default::default()).map_err(|e| e.to_string())
}

/// Validates and decodes a view sample.
pub fn decode_view(h: &FrameHeader, payload: &[u8]) -> std::result::Result<ViewFrame, String> {
    check_header(h, payload, KIND_VIEW)?;
    let (w, hh) = (h.width, h.height);
    let camera = Camera::from_world_to_camera_3x4(format!("view_{:05}", h.sequence), w, hh, h.intrinsics, &h.world_to_camera);
    camera.validate().map_err(|e| format!("invalid camera: {e}"))?;
    if h.planes & !(PLANE_RGB8 | PLANE_DEPTH_F32) != 0 {
        return Err(format!("unknown plane bits 0x{:x}", h.planes));
    }
    let npx = (w as usize) * (hh as usize);
    let rgb_len = if h.planes & PLANE_RGB8 != 0 { 3 * npx } else { 0 };
    let depth_len = if h.planes & PLANE_DEPTH_F32 != 0 { 4 * npx } else { 0 };
    if payload.len() != rgb_len + depth_len {
        return Err(format!("planes 0x{:x} at {w}x{hh} need {} payload bytes, got {}", h.planes, rgb_len + depth_len, payload.len()));
    }
    let priors = if depth_len > 0 {
        let depth = floats(&payload[rgb_len..]);
        if depth.iter().any(|d| !d.is_finite()) {
            return Err("depth plane holds non-finite values".into());
        }
        Some(super::priors_from_images(&camera, (rgb_len > 0).then(|| &payload[..rgb_len]), depth))
    } else {
        None
    };
    Ok(ViewFrame { sequence: h.sequence, camera, priors })
}

/// Decodes a mesh snapshot.
pub fn decode_mesh(h: &FrameHeader, payload: &[u8]) -> std::result::Result<Mesh, String> {
    check_header(h, payload, KIND_MESH)?;
    let (v, t) = (h.count as usize, h.aux as usize);
    if payload.len() != 15 * v + 12 * t {
        return Err(format!("{v} vertices and {t} triangles need {} bytes, got {}", 15 * v + 12 * t, payload.len()));
    }
    let pos = floats(&payload[..12 * v]);
    let col = &payload[12 * v..15 * v];
    let idx: Vec<u32> = payload[15 * v..].chunks_exact(4).map(|c| u32::from_le_bytes(c.try_into().unwrap())).collect();
    if idx.iter().any(|&i| i as usize >= v) {
        return Err("a triangle index is out of range".into());
    }
    let mut m = Mesh {
        positions: pos.chunks_exact(3).map(|c| glam::Vec3::new(c[0], c[1], c[2])).collect(),
        colors: col.chunks_exact(3).map(|c| [c[0], c[1], c[2]].map(|x| x as f32 / 255.0)).collect(),
        triangles: idx.chunks_exact(3).map(|c| [c[0], c[1], c[2]]).collect(),
        normals: vec![],
    };
    m.compute_normals();
    Ok(m)
}

/// Publishes scenes and views like a trainer would.
pub struct TrainerPublisher {
    _node: Node<ipc::Service>,
    views_service: Service,
    scene: iceoryx2::port::publisher::Publisher<ipc::Service, [u8], FrameHeader>,
    views: iceoryx2::port::publisher::Publisher<ipc::Service, [u8], FrameHeader>,
    notifier: iceoryx2::port::notifier::Notifier<ipc::Service>,
    listener: iceoryx2::port::listener::Listener<ipc::Service>,
    progress: iceoryx2::port::subscriber::Subscriber<ipc::Service, u64, ()>,
    heartbeat: iceoryx2::port::subscriber::Subscriber<ipc::Service, u64, ()>,
    sent: std::cell::Cell<u64>,
    /// Views the server reported processed.
    taken: std::cell::Cell<u64>,
    /// When the last heartbeat arrived (None before the first).
    last_heartbeat: std::cell::Cell<Option<std::time::Instant>>,
}

fn publisher(svc: &Service, backpressure: BackpressureStrategy) -> Result<iceoryx2::port::publisher::Publisher<ipc::Service, [u8], FrameHeader>> {
    svc.publisher_builder()
        .initial_max_slice_len(1 << 22)
        .allocation_strategy(AllocationStrategy::PowerOfTwo)
        .backpressure_strategy(backpressure)
        .create()
        .map_err(|e| ipc_err("publisher")(&e))
}

fn send(p: &iceoryx2::port::publisher::Publisher<ipc::Service, [u8], FrameHeader>, h: FrameHeader, payload: &[u8]) -> Result<()> {
    let mut s = p.loan_slice_uninit(payload.len()).map_err(|e| ipc_err("loan")(&e))?;
    *s.user_header_mut() = h;
    let s = s.write_from_slice(payload);
    s.send().map_err(|e| ipc_err("send")(&e))?;
    Ok(())
}

impl TrainerPublisher {
    pub fn new(base: &str) -> Result<Self> {
        let node = make_node("anygs2mesh-publisher")?;
        let scene = publisher(&service(&node, &format!("{base}/scene"), Stream::Lossless)?, BackpressureStrategy::RetryUntilDelivered)?;
        let views_service = service(&node, &format!("{base}/views"), Stream::Lossless)?;
        let views = publisher(&views_service, BackpressureStrategy::RetryUntilDelivered)?;
        let ev = events(&node, base)?;
        let notifier = ev.notifier_builder().create().map_err(|e| ipc_err("notifier")(&e))?;
        let listener = ev.listener_builder().create().map_err(|e| ipc_err("listener")(&e))?;
        let progress = progress_service(&node, base)?.subscriber_builder().create().map_err(|e| ipc_err("subscriber")(&e))?;
        let heartbeat = heartbeat_service(&node, base)?.subscriber_builder().create().map_err(|e| ipc_err("subscriber")(&e))?;
        Ok(TrainerPublisher {
            _node: node,
            views_service,
            scene,
            views,
            notifier,
            listener,
            progress,
            heartbeat,
            sent: Default::default(),
            taken: Default::default(),
            last_heartbeat: Default::default(),
        })
    }

    /// Reads the server's progress and heartbeat; an error once a server that was heard
    /// has been silent for [`HEARTBEAT_TIMEOUT`] (it died or hangs).
    fn poll_server(&self) -> Result<bool> {
        let mut advanced = false;
        while let Some(s) = self.progress.receive().map_err(|e| ipc_err("receive")(&e))? {
            if *s.payload() > self.taken.get() {
                self.taken.set(*s.payload());
                advanced = true;
            }
        }
        while self.heartbeat.receive().map_err(|e| ipc_err("receive")(&e))?.is_some() {
            self.last_heartbeat.set(Some(std::time::Instant::now()));
        }
        if let Some(t) = self.last_heartbeat.get()
            && t.elapsed() > HEARTBEAT_TIMEOUT
        {
            return Err(Error::PeerGone(format!(
                "the server stopped responding: no heartbeat for {:.1} s ({} views sent, {} processed)",
                t.elapsed().as_secs_f64(),
                self.sent.get(),
                self.taken.get()
            )));
        }
        Ok(advanced)
    }

    /// Views the server has reported processed (reads its latest report; fails when its
    /// heartbeat stopped).
    pub fn processed(&self) -> Result<u64> {
        self.poll_server()?;
        Ok(self.taken.get())
    }

    /// Waits until a subscriber is connected to the view stream (false on timeout).
    pub fn waiting_for_subscriber(&self, timeout: Duration) -> bool {
        let t = std::time::Instant::now();
        while t.elapsed() < timeout {
            if self.views_service.dynamic_config().number_of_subscribers() > 0 {
                let _ = iceoryx2::port::update_connections::UpdateConnections::update_connections(&self.views);
                return true;
            }
            std::thread::sleep(Duration::from_millis(20));
        }
        false
    }

    pub fn publish_scene(&self, s: &GaussianScene, sequence: u64) -> Result<()> {
        let (h, p) = encode_scene(s, sequence);
        self.publish_raw_scene(h, &p)
    }

    /// Sends an arbitrary (possibly malformed) scene sample: for tests of the receiver.
    pub fn publish_raw_scene(&self, h: FrameHeader, p: &[u8]) -> Result<()> {
        send(&self.scene, h, p)?;
        self.notify(EVENT_SCENE)
    }

    pub fn publish_view(&self, v: &ViewFrame) -> Result<()> {
        let (h, p) = encode_view(v);
        self.publish_raw_view(h, &p)
    }

    /// Sends an arbitrary (possibly malformed) view sample: for tests of the receiver.
    /// Waits while [`WINDOW`] views are in flight (sent but not yet processed); fails when
    /// the server's heartbeat stops, or after 60 s without progress from a server that
    /// sends none.
    pub fn publish_raw_view(&self, h: FrameHeader, p: &[u8]) -> Result<()> {
        let mut last_progress = std::time::Instant::now();
        loop {
            if self.poll_server()? {
                last_progress = std::time::Instant::now();
            }
            if self.sent.get() < self.taken.get() + WINDOW {
                break;
            }
            if self.last_heartbeat.get().is_none() && last_progress.elapsed() > Duration::from_secs(60) {
                return Err(Error::PeerGone(format!("the subscriber processed no view for 60 s ({} sent, {} processed)", self.sent.get(), self.taken.get())));
            }
            std::thread::sleep(Duration::from_millis(2));
        }
        send(&self.views, h, p)?;
        self.sent.set(self.sent.get() + 1);
        self.notify(EVENT_VIEW)
    }

    /// Tells subscribers the stream has ended and waits (up to `timeout`) until a
    /// subscriber acknowledges that it has processed every view (a publisher that exits
    /// right after sending would otherwise take its undelivered samples with it). Returns
    /// whether the acknowledgement came; fails when the server's heartbeat stops.
    pub fn end(&self, timeout: Duration) -> Result<bool> {
        self.notify(EVENT_END)?;
        let t = std::time::Instant::now();
        while t.elapsed() < timeout {
            self.poll_server()?;
            let mut acked = false;
            self.listener.timed_wait(|ev| acked |= ev.id.as_value() == EVENT_END_ACK, Duration::from_millis(50)).map_err(|e| ipc_err("listener")(&e))?;
            if acked {
                return Ok(true);
            }
            if self.views_service.dynamic_config().number_of_subscribers() == 0 {
                return Ok(false);
            }
        }
        Ok(false)
    }

    fn notify(&self, id: usize) -> Result<()> {
        self.notifier.notify_with_custom_event_id(EventId::new(id)).map_err(|e| ipc_err("notify")(&e))?;
        Ok(())
    }
}

/// How an iceoryx2 source ends.
#[derive(Debug, Clone, Copy)]
pub struct ServeOptions {
    /// End after this long without any sample (None: run until END or Ctrl-C).
    pub idle_timeout: Option<Duration>,
}

/// What `serve` reports to publishers as processed: the pipeline's counter of views done
/// ([`crate::stream::pipeline::PipelineConfig::processed`]), or `None` to report views taken.
pub type ProcessedCounter = Option<std::sync::Arc<std::sync::atomic::AtomicU64>>;

/// Publishes `N/heartbeat` every [`HEARTBEAT_PERIOD`] from its own thread (so a server
/// busy in a long view still proves it is alive) until dropped.
struct Heartbeat {
    stop: std::sync::Arc<AtomicBool>,
    thread: Option<std::thread::JoinHandle<()>>,
}

impl Heartbeat {
    fn start(base: &str) -> Result<Self> {
        let stop = std::sync::Arc::new(AtomicBool::new(false));
        let (ready_tx, ready_rx) = std::sync::mpsc::channel::<Result<()>>();
        let (b, st) = (base.to_string(), stop.clone());
        let thread = std::thread::spawn(move || {
            let setup = || -> Result<_> {
                let node = make_node("anygs2mesh-heartbeat")?;
                let p = heartbeat_service(&node, &b)?.publisher_builder().create().map_err(|e| ipc_err("publisher")(&e))?;
                Ok((node, p))
            };
            let (_node, p) = match setup() {
                Ok(x) => {
                    let _ = ready_tx.send(Ok(()));
                    x
                }
                Err(e) => {
                    let _ = ready_tx.send(Err(e));
                    return;
                }
            };
            let t0 = std::time::Instant::now();
            while !st.load(Ordering::SeqCst) {
                let _ = p.send_copy(t0.elapsed().as_millis() as u64);
                std::thread::sleep(HEARTBEAT_PERIOD);
            }
        });
        ready_rx.recv().map_err(|_| Error::StagePanicked("heartbeat"))??;
        Ok(Heartbeat { stop, thread: Some(thread) })
    }
}

impl Drop for Heartbeat {
    fn drop(&mut self) {
        self.stop.store(true, Ordering::SeqCst);
        if let Some(t) = self.thread.take() {
            let _ = t.join();
        }
    }
}

/// Subscribes to `base`'s scene and view streams and sends what arrives to `tx` until the
/// publisher signals the end, `stop` is set, or the idle timeout passes. Malformed samples
/// are sent as [`Input::Rejected`]; the source keeps running.
pub fn serve(base: &str, tx: crossbeam::channel::Sender<Input>, stop: &AtomicBool, opts: ServeOptions, processed: ProcessedCounter) -> Result<()> {
    let node = make_node("anygs2mesh-serve")?;
    let scene_sub = service(&node, &format!("{base}/scene"), Stream::Lossless)?.subscriber_builder().create().map_err(|e| ipc_err("subscriber")(&e))?;
    let view_sub = service(&node, &format!("{base}/views"), Stream::Lossless)?.subscriber_builder().create().map_err(|e| ipc_err("subscriber")(&e))?;
    let ev = events(&node, base)?;
    let listener = ev.listener_builder().create().map_err(|e| ipc_err("listener")(&e))?;
    let notifier = ev.notifier_builder().create().map_err(|e| ipc_err("notifier")(&e))?;
    let progress = progress_service(&node, base)?.publisher_builder().create().map_err(|e| ipc_err("publisher")(&e))?;
    let _heartbeat = Heartbeat::start(base)?;
    let mut taken = 0u64;
    let mut reported = u64::MAX;
    // Views done: the pipeline's count when it keeps one, else views taken.
    let done = |taken: u64| processed.as_ref().map_or(taken, |c| c.load(Ordering::SeqCst));
    tracing::info!("serving on iceoryx2 services '{base}/scene', '{base}/views' (events '{base}/events')");
    let mut last = std::time::Instant::now();
    let mut ended = false;
    let report = |taken: u64, reported: &mut u64| {
        let n = done(taken);
        if n != *reported {
            let _ = progress.send_copy(n);
            *reported = n;
        }
    };
    loop {
        report(taken, &mut reported);
        if stop.load(Ordering::SeqCst) {
            break;
        }
        let mut got_end = false;
        listener
            .timed_wait(
                |ev| {
                    if ev.id.as_value() == EVENT_END {
                        got_end = true;
                    }
                },
                Duration::from_millis(5),
            )
            .map_err(|e| ipc_err("listener")(&e))?;
        let mut any = false;
        while let Some(s) = scene_sub.receive().map_err(|e| ipc_err("receive")(&e))? {
            any = true;
            let h = *s.user_header();
            let item = match decode_scene(&h, s.payload()) {
                Ok(sc) => Input::Scene { scene: sc, sequence: h.sequence },
                Err(r) => Input::Rejected { sequence: h.sequence, reason: format!("iceoryx2 scene {}: {r}", h.sequence) },
            };
            if tx.send(item).is_err() {
                return Ok(());
            }
        }
        while let Some(s) = view_sub.receive().map_err(|e| ipc_err("receive")(&e))? {
            any = true;
            taken += 1;
            let h = *s.user_header();
            let item = match decode_view(&h, s.payload()) {
                Ok(v) => Input::View(v),
                Err(r) => Input::Rejected { sequence: h.sequence, reason: format!("iceoryx2 view {}: {r}", h.sequence) },
            };
            if tx.send(item).is_err() {
                return Ok(());
            }
        }
        if any {
            last = std::time::Instant::now();
        }
        if got_end {
            ended = true;
        }
        // After END, drain what is still buffered, wait until every view taken has been
        // processed (views held for a scene that never came are only rejected when the
        // stream ends: 5 s without progress ends the wait), acknowledge, then stop.
        if ended && !any {
            let mut last_n = done(taken);
            let mut since = std::time::Instant::now();
            while done(taken) < taken && since.elapsed() < END_WAIT && !stop.load(Ordering::SeqCst) {
                std::thread::sleep(Duration::from_millis(2));
                report(taken, &mut reported);
                if done(taken) != last_n {
                    last_n = done(taken);
                    since = std::time::Instant::now();
                }
            }
            report(taken, &mut reported);
            let _ = notifier.notify_with_custom_event_id(EventId::new(EVENT_END_ACK));
            break;
        }
        if let Some(t) = opts.idle_timeout
            && last.elapsed() > t
        {
            tracing::info!("no sample for {t:?}: ending the stream");
            break;
        }
    }
    Ok(())
}

/// A decoded [`KIND_MESH_REGIONS`] sample.
#[derive(Debug, Clone)]
pub struct MeshRegions {
    /// The update this sample brings a client to (a keyframe: the update it equals).
    pub update: u64,
    /// The view it follows.
    pub sequence: u64,
    /// Replace everything (else: replace only these regions).
    pub keyframe: bool,
    /// The update after the last view: the client's mesh now equals the final mesh.
    pub final_: bool,
    /// Region meshes (colours 8-bit, no normals); an empty mesh removes the region.
    pub regions: Vec<(RegionKey, Mesh)>,
}

/// Encodes regions: per region `i32 x, y, z; u32 V, T; f32 positions V x 3; u32 indices
/// T x 3 (into this region's vertices); u8 colours V x 3; zero padding to 4 bytes`.
pub fn encode_mesh_regions(update: u64, sequence: u64, flags: u32, regions: &[(RegionKey, &Mesh)]) -> (FrameHeader, Vec<u8>) {
    let bytes: usize = regions.iter().map(|(_, m)| 20 + 15 * m.positions.len() + 12 * m.triangles.len() + 3).sum();
    let mut p = Vec::with_capacity(bytes);
    for (k, m) in regions {
        for c in k.0 {
            p.extend_from_slice(&c.to_le_bytes());
        }
        p.extend_from_slice(&(m.positions.len() as u32).to_le_bytes());
        p.extend_from_slice(&(m.triangles.len() as u32).to_le_bytes());
        p.extend_from_slice(bytemuck::cast_slice::<glam::Vec3, u8>(&m.positions));
        p.extend_from_slice(bytemuck::cast_slice::<[u32; 3], u8>(&m.triangles));
        p.extend(m.colors.iter().flat_map(|c| c.map(|v| (v.clamp(0.0, 1.0) * 255.0).round() as u8)));
        p.resize(p.len().next_multiple_of(4), 0);
    }
    let h = FrameHeader {
        magic: MAGIC,
        version: VERSION,
        kind: KIND_MESH_REGIONS,
        sequence,
        payload_len: p.len() as u64,
        // the update number travels in the otherwise unused view fields
        width: update as u32,
        height: (update >> 32) as u32,
        count: regions.len() as u32,
        aux: flags,
        ..Default::default()
    };
    (h, p)
}

/// Validates and decodes a [`KIND_MESH_REGIONS`] sample.
pub fn decode_mesh_regions(h: &FrameHeader, payload: &[u8]) -> std::result::Result<MeshRegions, String> {
    check_header(h, payload, KIND_MESH_REGIONS)?;
    if h.aux & !(MESH_KEYFRAME | MESH_FINAL) != 0 {
        return Err(format!("unknown mesh flags 0x{:x}", h.aux));
    }
    let mut at = 0usize;
    let mut take = |n: usize, what: &str| -> std::result::Result<&[u8], String> {
        let end = at.checked_add(n).filter(|&e| e <= payload.len()).ok_or_else(|| format!("region data cut at byte {at} ({what}: {n} bytes needed)"))?;
        let b = &payload[at..end];
        at = end;
        Ok(b)
    };
    let mut regions = Vec::with_capacity((h.count as usize).min(1 << 16));
    for r in 0..h.count {
        let head = take(20, "region header")?;
        let w = |i: usize| u32::from_le_bytes(head[4 * i..4 * i + 4].try_into().unwrap());
        let key = RegionKey([w(0) as i32, w(1) as i32, w(2) as i32]);
        let (v, t) = (w(3) as usize, w(4) as usize);
        let pos = floats(take(12 * v, "positions")?);
        let idx: Vec<u32> = take(12 * t, "indices")?.chunks_exact(4).map(|c| u32::from_le_bytes(c.try_into().unwrap())).collect();
        let col = take(3 * v, "colours")?.to_vec();
        take((3 * v).next_multiple_of(4) - 3 * v, "padding")?;
        if idx.iter().any(|&i| i as usize >= v) {
            return Err(format!("region {r} ({}): a triangle index is out of range", key.name()));
        }
        if pos.iter().any(|x| !x.is_finite()) {
            return Err(format!("region {r} ({}): non-finite vertex", key.name()));
        }
        let m = Mesh {
            positions: pos.chunks_exact(3).map(|c| glam::Vec3::new(c[0], c[1], c[2])).collect(),
            colors: col.chunks_exact(3).map(|c| [c[0], c[1], c[2]].map(|x| x as f32 / 255.0)).collect(),
            triangles: idx.chunks_exact(3).map(|c| [c[0], c[1], c[2]]).collect(),
            normals: vec![],
        };
        regions.push((key, m));
    }
    if at != payload.len() {
        return Err(format!("{} bytes after the last of {} regions", payload.len() - at, h.count));
    }
    Ok(MeshRegions {
        update: h.width as u64 | ((h.height as u64) << 32),
        sequence: h.sequence,
        keyframe: h.aux & MESH_KEYFRAME != 0,
        final_: h.aux & MESH_FINAL != 0,
        regions,
    })
}

/// Publishes the mesh on `base/mesh` as region updates after every view, a keyframe (every
/// region) every [`KEYFRAME_EVERY`] updates and whenever a client asks
/// ([`EVENT_KEYFRAME_REQUEST`]), and the final update flagged [`MESH_FINAL`] (followed by
/// event [`EVENT_FINAL_MESH`]).
pub struct MeshPublisher {
    _node: Node<ipc::Service>,
    publisher: iceoryx2::port::publisher::Publisher<ipc::Service, [u8], FrameHeader>,
    notifier: iceoryx2::port::notifier::Notifier<ipc::Service>,
    listener: iceoryx2::port::listener::Listener<ipc::Service>,
    /// What clients hold after the last update: every region's mesh.
    regions: std::collections::BTreeMap<RegionKey, std::sync::Arc<Mesh>>,
    last_update: Option<(u64, u64)>,
    since_keyframe: u64,
}

impl MeshPublisher {
    pub fn new(base: &str) -> Result<Self> {
        let node = make_node("anygs2mesh-mesh")?;
        let publisher = publisher(&service(&node, &format!("{base}/mesh"), Stream::Updates)?, BackpressureStrategy::DiscardData)?;
        let ev = events(&node, base)?;
        let notifier = ev.notifier_builder().create().map_err(|e| ipc_err("notifier")(&e))?;
        let listener = ev.listener_builder().create().map_err(|e| ipc_err("listener")(&e))?;
        Ok(MeshPublisher { _node: node, publisher, notifier, listener, regions: Default::default(), last_update: None, since_keyframe: 0 })
    }

    /// Publishes one update (and a keyframe after it when one is due or was asked for).
    pub fn publish(&mut self, u: &MeshUpdate) -> Result<()> {
        for (k, m) in &u.regions {
            if m.triangles.is_empty() {
                self.regions.remove(k);
            } else {
                self.regions.insert(*k, m.clone());
            }
        }
        let fin = if u.kind == DeltaKind::Final { MESH_FINAL } else { 0 };
        let list: Vec<(RegionKey, &Mesh)> = u.regions.iter().map(|(k, m)| (*k, &**m)).collect();
        let (h, p) = encode_mesh_regions(u.update, u.sequence, fin, &list);
        send(&self.publisher, h, &p)?;
        self.last_update = Some((u.update, u.sequence));
        self.since_keyframe += 1;
        let mut asked = false;
        self.listener.try_wait(|ev| asked |= ev.id.as_value() == EVENT_KEYFRAME_REQUEST).map_err(|e| ipc_err("listener")(&e))?;
        if asked || self.since_keyframe >= KEYFRAME_EVERY {
            self.keyframe(fin)?;
        }
        let ev = if fin != 0 { EVENT_FINAL_MESH } else { EVENT_MESH };
        self.notifier.notify_with_custom_event_id(EventId::new(ev)).map_err(|e| ipc_err("notify")(&e))?;
        Ok(())
    }

    /// Sends every region as one keyframe sample.
    fn keyframe(&mut self, flags: u32) -> Result<()> {
        let Some((update, sequence)) = self.last_update else { return Ok(()) };
        let list: Vec<(RegionKey, &Mesh)> = self.regions.iter().map(|(k, m)| (*k, &**m)).collect();
        let (h, p) = encode_mesh_regions(update, sequence, flags | MESH_KEYFRAME, &list);
        send(&self.publisher, h, &p)?;
        self.since_keyframe = 0;
        Ok(())
    }
}

impl crate::stream::pipeline::Sink for MeshPublisher {
    fn mesh_need(&self) -> MeshNeed {
        MeshNeed::Delta
    }
    fn on_step(&mut self, step: &crate::stream::pipeline::Step) -> Result<()> {
        self.publish(step.update.as_ref().expect("asked for deltas"))
    }
    fn finish(&mut self, _mesh: &Mesh, final_update: Option<&MeshUpdate>) -> Result<()> {
        match final_update {
            Some(u) => self.publish(u),
            None => Ok(()),
        }
    }
}

/// A client of `base/mesh` that rebuilds the mesh from updates (what a viewer does; the
/// Python example `examples/mesh_subscriber.py` does the same): applies a keyframe
/// whole, a delta only when it is the next update, and asks for a keyframe when it joins
/// late or sees a gap.
pub struct MeshClient {
    _node: Node<ipc::Service>,
    sub: iceoryx2::port::subscriber::Subscriber<ipc::Service, [u8], FrameHeader>,
    notifier: iceoryx2::port::notifier::Notifier<ipc::Service>,
    mesh: RegionMeshes,
    /// The update the mesh equals, once synchronised.
    at: Option<u64>,
    sequence: u64,
    final_: bool,
    asked: Option<std::time::Instant>,
}

impl MeshClient {
    pub fn new(base: &str) -> Result<Self> {
        let node = make_node("anygs2mesh-mesh-client")?;
        let sub = service(&node, &format!("{base}/mesh"), Stream::Updates)?.subscriber_builder().create().map_err(|e| ipc_err("subscriber")(&e))?;
        let notifier = events(&node, base)?.notifier_builder().create().map_err(|e| ipc_err("notifier")(&e))?;
        Ok(MeshClient { _node: node, sub, notifier, mesh: Default::default(), at: None, sequence: 0, final_: false, asked: None })
    }

    /// Applies every sample received so far. Returns how many were applied.
    pub fn poll(&mut self) -> Result<usize> {
        let mut applied = 0;
        while let Some(s) = self.sub.receive().map_err(|e| ipc_err("receive")(&e))? {
            let m = decode_mesh_regions(s.user_header(), s.payload()).map_err(|e| Error::input("iceoryx2 mesh update", e))?;
            let next = self.at.map_or(0, |a| a + 1);
            if m.keyframe {
                self.mesh = Default::default();
            } else if m.update != next || (self.at.is_none() && m.update != 0) {
                if self.at.is_some_and(|a| m.update <= a) {
                    continue; // already part of the keyframe we hold
                }
                // A gap (or a late join): wait for a keyframe.
                self.at = None;
                self.request_keyframe()?;
                continue;
            }
            for (k, r) in m.regions {
                self.mesh.apply(k, r);
            }
            self.at = Some(m.update);
            self.sequence = m.sequence;
            self.final_ |= m.final_;
            applied += 1;
        }
        Ok(applied)
    }

    fn request_keyframe(&mut self) -> Result<()> {
        if self.asked.is_none_or(|t| t.elapsed() > Duration::from_millis(500)) {
            self.notifier.notify_with_custom_event_id(EventId::new(EVENT_KEYFRAME_REQUEST)).map_err(|e| ipc_err("notify")(&e))?;
            self.asked = Some(std::time::Instant::now());
        }
        Ok(())
    }

    /// Asks for a keyframe now (a client that joins mid-stream).
    pub fn join(&mut self) -> Result<()> {
        self.asked = None;
        self.request_keyframe()
    }

    /// Whether the mesh is synchronised with the stream (and at which update).
    pub fn update(&self) -> Option<u64> {
        self.at
    }

    /// The view the mesh follows.
    pub fn sequence(&self) -> u64 {
        self.sequence
    }

    /// Whether the final update arrived.
    pub fn is_final(&self) -> bool {
        self.final_
    }

    /// The rebuilt mesh.
    pub fn mesh(&self) -> Mesh {
        self.mesh.assemble()
    }
}
