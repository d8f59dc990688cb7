//! iceoryx2 services (same-host shared memory): a trainer publishes the scene and views,
//! `anygs2mesh serve` subscribes, and the partial mesh is published after every view.
//!
//! Services for a base name `N` (see `schemas/iceoryx2.md` for the byte layout):
//! `N/scene`, `N/views`, `N/mesh` (publish-subscribe of `[u8]` with a [`FrameHeader`] user
//! header) and `N/events` (event ids [`EVENT_SCENE`], [`EVENT_VIEW`], [`EVENT_MESH`],
//! [`EVENT_END`]). Scene and view streams are lossless (no safe overflow, the publisher
//! waits for slow subscribers); the mesh stream keeps only the newest snapshots so a slow
//! viewer never stalls reconstruction.

use super::Input;
use super::ViewFrame;
use crate::camera::Camera;
use crate::error::{Error, Result};
use crate::fusion::Mesh;
use crate::render::RenderOutput;
use crate::scene::GaussianScene;
use core::time::Duration;
use iceoryx2::prelude::*;
use std::sync::atomic::{AtomicBool, Ordering};

/// `"AG2M"` in little-endian byte order.
pub const MAGIC: u32 = u32::from_le_bytes(*b"AG2M");
/// Wire format version.
pub const VERSION: u16 = 1;
pub const KIND_SCENE: u16 = 1;
pub const KIND_VIEW: u16 = 2;
pub const KIND_MESH: u16 = 3;
/// View planes present in the payload (bit set), in this order.
pub const PLANE_RGB8: u32 = 1;
pub const PLANE_DEPTH_F32: u32 = 2;
pub const EVENT_SCENE: usize = 1;
pub const EVENT_VIEW: usize = 2;
pub const EVENT_MESH: usize = 3;
pub const EVENT_END: usize = 4;
/// Sent by `serve` once it has drained everything that came before an [`EVENT_END`].
pub const EVENT_END_ACK: usize = 5;
/// Views a publisher keeps in flight before it waits for `serve` to take them (credit
/// flow control on `N/progress`: iceoryx2 0.10 drops samples silently when a lossless
/// publisher outruns its subscriber by more than the subscriber's buffer).
pub const WINDOW: u64 = 4;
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
        .map_err(|e| Error::Config(format!("cannot create iceoryx2 node: {e:?}")))?;
    // Remove what crashed publishers left behind, so a restarted trainer can reconnect.
    let _ = node.try_cleanup_dead_nodes();
    Ok(node)
}

fn ipc_err(what: &str) -> impl Fn(&dyn std::fmt::Debug) -> Error + '_ {
    move |e| Error::Config(format!("iceoryx2 {what}: {e:?}"))
}

#[derive(Clone, Copy, PartialEq)]
enum Stream {
    Lossless,
    Latest,
}

fn service(node: &Node<ipc::Service>, name: &str, stream: Stream) -> Result<Service> {
    let sn: ServiceName = name.try_into().map_err(|e| Error::Config(format!("service name '{name}': {e:?}")))?;
    let b = node.service_builder(&sn).publish_subscribe::<[u8]>().user_header::<FrameHeader>();
    let b = match stream {
        Stream::Lossless => b.enable_safe_overflow(false).subscriber_max_buffer_size(8).history_size(if name.ends_with("/scene") { 1 } else { 0 }),
        Stream::Latest => b.enable_safe_overflow(true).subscriber_max_buffer_size(2).history_size(1),
    };
    b.max_publishers(4).max_subscribers(8).open_or_create().map_err(|e| ipc_err(&format!("service '{name}'"))(&e))
}

fn events(node: &Node<ipc::Service>, base: &str) -> Result<iceoryx2::service::port_factory::event::PortFactory<ipc::Service>> {
    let name = format!("{base}/events");
    let sn: ServiceName = name.as_str().try_into().map_err(|e| Error::Config(format!("service name '{name}': {e:?}")))?;
    node.service_builder(&sn).event().max_notifiers(8).max_listeners(8).open_or_create().map_err(|e| ipc_err("event service")(&e))
}

type ProgressService = iceoryx2::service::port_factory::publish_subscribe::PortFactory<ipc::Service, u64, ()>;

/// `N/progress`: the number of views `serve` has taken so far (newest value wins).
fn progress_service(node: &Node<ipc::Service>, base: &str) -> Result<ProgressService> {
    let name = format!("{base}/progress");
    let sn: ServiceName = name.as_str().try_into().map_err(|e| Error::Config(format!("service name '{name}': {e:?}")))?;
    node.service_builder(&sn)
        .publish_subscribe::<u64>()
        .enable_safe_overflow(true)
        .subscriber_max_buffer_size(2)
        .history_size(1)
        .max_publishers(4)
        .max_subscribers(8)
        .open_or_create()
        .map_err(|e| ipc_err("progress service")(&e))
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
        let mask: Vec<bool> = depth.iter().map(|&d| d > 0.0).collect();
        let normal = crate::depth::normals::normals_from_depth(&camera, &depth, crate::depth::normals::NormalFrame::World);
        Some(RenderOutput {
            width: w,
            height: hh,
            rgb: if rgb_len > 0 { payload[..rgb_len].iter().map(|&v| v as f32 / 255.0).collect() } else { vec![0.5; 3 * npx] },
            alpha: mask.iter().map(|&m| m as u8 as f32).collect(),
            depth_expected: depth.clone(),
            depth_median: depth,
            // normals derived from the depth (world frame), as the network was trained on
            normal,
            mask,
            visible: 0,
            intersections: 0,
        })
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
    sent: std::cell::Cell<u64>,
    taken: std::cell::Cell<u64>,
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
        Ok(TrainerPublisher { _node: node, views_service, scene, views, notifier, listener, progress, sent: Default::default(), taken: Default::default() })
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
    /// Waits while [`WINDOW`] views are in flight (up to 60 s without progress).
    pub fn publish_raw_view(&self, h: FrameHeader, p: &[u8]) -> Result<()> {
        let mut last_progress = std::time::Instant::now();
        loop {
            while let Some(s) = self.progress.receive().map_err(|e| ipc_err("receive")(&e))? {
                if *s.payload() > self.taken.get() {
                    self.taken.set(*s.payload());
                    last_progress = std::time::Instant::now();
                }
            }
            if self.sent.get() < self.taken.get() + WINDOW {
                break;
            }
            if last_progress.elapsed() > Duration::from_secs(60) {
                return Err(Error::Config(format!("the subscriber took no view for 60 s ({} sent, {} taken)", self.sent.get(), self.taken.get())));
            }
            std::thread::sleep(Duration::from_millis(2));
        }
        send(&self.views, h, p)?;
        self.sent.set(self.sent.get() + 1);
        self.notify(EVENT_VIEW)
    }

    /// Tells subscribers the stream has ended and waits (up to `timeout`) until a
    /// subscriber acknowledges that it has taken every sample: a publisher that exits
    /// right after sending would otherwise take its undelivered samples with it.
    /// Returns whether the acknowledgement came.
    pub fn end(&self, timeout: Duration) -> Result<bool> {
        self.notify(EVENT_END)?;
        let t = std::time::Instant::now();
        while t.elapsed() < timeout {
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

/// Subscribes to `base`'s scene and view streams and sends what arrives to `tx` until the
/// publisher signals the end, `stop` is set, or the idle timeout passes. Malformed samples
/// are sent as [`Input::Rejected`]; the source keeps running.
pub fn serve(base: &str, tx: crossbeam::channel::Sender<Input>, stop: &AtomicBool, opts: ServeOptions) -> Result<()> {
    let node = make_node("anygs2mesh-serve")?;
    let scene_sub = service(&node, &format!("{base}/scene"), Stream::Lossless)?.subscriber_builder().create().map_err(|e| ipc_err("subscriber")(&e))?;
    let view_sub = service(&node, &format!("{base}/views"), Stream::Lossless)?.subscriber_builder().create().map_err(|e| ipc_err("subscriber")(&e))?;
    let ev = events(&node, base)?;
    let listener = ev.listener_builder().create().map_err(|e| ipc_err("listener")(&e))?;
    let notifier = ev.notifier_builder().create().map_err(|e| ipc_err("notifier")(&e))?;
    let progress = progress_service(&node, base)?.publisher_builder().create().map_err(|e| ipc_err("publisher")(&e))?;
    let mut taken = 0u64;
    tracing::info!("serving on iceoryx2 services '{base}/scene', '{base}/views' (events '{base}/events')");
    let mut last = std::time::Instant::now();
    let mut ended = false;
    loop {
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
                Duration::from_millis(50),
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
            let _ = progress.send_copy(taken);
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
        // After END, drain what is still buffered, acknowledge, then stop.
        if ended && !any {
            let _ = notifier.notify_with_custom_event_id(EventId::new(EVENT_END_ACK));
            break;
        }
        if let Some(t) = opts.idle_timeout {
            if last.elapsed() > t {
                tracing::info!("no sample for {t:?}: ending the stream");
                break;
            }
        }
    }
    Ok(())
}

/// Publishes the partial mesh after every view on `base/mesh`.
pub struct MeshPublisher {
    _node: Node<ipc::Service>,
    publisher: iceoryx2::port::publisher::Publisher<ipc::Service, [u8], FrameHeader>,
    notifier: iceoryx2::port::notifier::Notifier<ipc::Service>,
}

impl MeshPublisher {
    pub fn new(base: &str) -> Result<Self> {
        let node = make_node("anygs2mesh-mesh")?;
        let publisher = publisher(&service(&node, &format!("{base}/mesh"), Stream::Latest)?, BackpressureStrategy::DiscardData)?;
        let notifier = events(&node, base)?.notifier_builder().create().map_err(|e| ipc_err("notifier")(&e))?;
        Ok(MeshPublisher { _node: node, publisher, notifier })
    }

    pub fn publish(&self, m: &Mesh, sequence: u64) -> Result<()> {
        let (h, p) = encode_mesh(m, sequence);
        send(&self.publisher, h, &p)?;
        self.notifier.notify_with_custom_event_id(EventId::new(EVENT_MESH)).map_err(|e| ipc_err("notify")(&e))?;
        Ok(())
    }
}

impl super::pipeline::Sink for MeshPublisher {
    fn needs_mesh(&self) -> bool {
        true
    }
    fn on_step(&mut self, step: &super::pipeline::Step) -> Result<()> {
        self.publish(step.mesh.as_ref().expect("asked for the mesh"), step.report.sequence)
    }
}

/// Subscribes to `base/mesh` (for clients and tests).
pub struct MeshSubscriber {
    _node: Node<ipc::Service>,
    sub: iceoryx2::port::subscriber::Subscriber<ipc::Service, [u8], FrameHeader>,
}

impl MeshSubscriber {
    pub fn new(base: &str) -> Result<Self> {
        let node = make_node("anygs2mesh-mesh-client")?;
        let sub = service(&node, &format!("{base}/mesh"), Stream::Latest)?.subscriber_builder().create().map_err(|e| ipc_err("subscriber")(&e))?;
        Ok(MeshSubscriber { _node: node, sub })
    }

    /// The newest snapshot received so far, if any.
    pub fn latest(&self) -> Result<Option<(u64, Mesh)>> {
        let mut out = None;
        while let Some(s) = self.sub.receive().map_err(|e| ipc_err("receive")(&e))? {
            let h = *s.user_header();
            out = Some((h.sequence, decode_mesh(&h, s.payload()).map_err(Error::Config)?));
        }
        Ok(out)
    }
}
