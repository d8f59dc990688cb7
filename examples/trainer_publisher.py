"""Publish a 3DGS scene and views to anygs2mesh over iceoryx2, the way a PyTorch trainer
would hook in (dependencies: PyPI `iceoryx2` and `numpy` only).

In a trainer, call `publisher.publish_scene(...)` with the current Gaussians (activated
values, as numpy float32 arrays) and `publisher.publish_view(...)` for every camera you
want reconstructed, optionally with your own rendered RGB and depth. The wire format is
documented in `schemas/README.md`.

Run against a server:
    anygs2mesh serve --service demo -o mesh.ply &
    python examples/trainer_publisher.py --service demo --scene out/sample/scene.ply --cameras out/sample/cameras.json
"""

import argparse
import ctypes
import json
import struct
import sys
import time

import numpy as np
import iceoryx2 as iox2

MAGIC = int.from_bytes(b"AG2M", "little")
VERSION = 1
KIND_SCENE, KIND_VIEW = 1, 2
PLANE_RGB8, PLANE_DEPTH_F32 = 1, 2
EVENT_SCENE, EVENT_VIEW, EVENT_END, EVENT_END_ACK = 1, 2, 4, 5
WINDOW = 4  # views in flight before waiting for anygs2mesh to process them (NAME/progress)
HEARTBEAT_TIMEOUT_S = 3.0  # serve publishes NAME/heartbeat every 200 ms


class ServerGone(RuntimeError):
    """The server stopped sending heartbeats (it died or hangs)."""


class FrameHeader(ctypes.Structure):
    """Matches `anygs2mesh::transport::ipc::FrameHeader` (112 bytes, C layout)."""

    _fields_ = [
        ("magic", ctypes.c_uint32),
        ("version", ctypes.c_uint16),
        ("kind", ctypes.c_uint16),
        ("sequence", ctypes.c_uint64),
        ("payload_len", ctypes.c_uint64),
        ("width", ctypes.c_uint32),
        ("height", ctypes.c_uint32),
        ("intrinsics", ctypes.c_float * 4),
        ("world_to_camera", ctypes.c_float * 12),
        ("planes", ctypes.c_uint32),
        ("count", ctypes.c_uint32),
        ("aux", ctypes.c_uint32),
        ("reserved", ctypes.c_uint32),
    ]

    @staticmethod
    def type_name() -> str:
        return "anygs2mesh.FrameHeader"


assert ctypes.sizeof(FrameHeader) == 112


def open_events(node, name: str):
    """The `NAME/events` service with the QoS anygs2mesh uses (it must match on every side)."""
    return (
        node.service_builder(iox2.ServiceName.new(f"{name}/events"))
        .event()
        .max_notifiers(8)
        .max_listeners(8)
        .open_or_create()
    )


class Publisher:
    """Publishes on `NAME/scene`, `NAME/views` and notifies `NAME/events`."""

    def __init__(self, name: str):
        iox2.set_log_level_from_env_or(iox2.LogLevel.Error)
        self.node = iox2.NodeBuilder.new().create(iox2.ServiceType.Ipc)
        self.scene = self._publisher(f"{name}/scene", history=1)
        self.views = self._publisher(f"{name}/views", history=0)
        events = open_events(self.node, name)
        self.notifier = events.notifier_builder().create()
        self.listener = events.listener_builder().create()
        self.progress = self._counter(f"{name}/progress")
        self.heartbeat = self._counter(f"{name}/heartbeat")
        self.last_heartbeat = None  # time.monotonic() of the last heartbeat heard
        self.sent = 0
        self.processed = 0

    def _counter(self, service: str):
        """A subscriber of a u64 service (NAME/progress, NAME/heartbeat): newest value wins."""
        svc = (
            self.node.service_builder(iox2.ServiceName.new(service))
            .publish_subscribe(ctypes.c_uint64)
            .enable_safe_overflow(True)
            .subscriber_max_buffer_size(2)
            .history_size(1)
            .max_publishers(4)
            .max_subscribers(8)
            .open_or_create()
        )
        return svc.subscriber_builder().create()

    def _poll_server(self):
        """Reads progress and heartbeat; raises ServerGone once a server that was heard has
        been silent for HEARTBEAT_TIMEOUT_S."""
        sample = self.progress.receive()
        while sample is not None:
            self.processed = max(self.processed, sample.payload().contents.value)
            sample = self.progress.receive()
        sample = self.heartbeat.receive()
        while sample is not None:
            self.last_heartbeat = time.monotonic()
            sample = self.heartbeat.receive()
        if self.last_heartbeat is not None and time.monotonic() - self.last_heartbeat > HEARTBEAT_TIMEOUT_S:
            raise ServerGone(f"anygs2mesh stopped responding: no heartbeat for {HEARTBEAT_TIMEOUT_S} s "
                             f"({self.sent} views sent, {self.processed} processed)")

    def _publisher(self, service: str, history: int):
        svc = (
            self.node.service_builder(iox2.ServiceName.new(service))
            .publish_subscribe(iox2.Slice[ctypes.c_uint8])
            .user_header(FrameHeader)
            .enable_safe_overflow(False)
            .subscriber_max_buffer_size(8)
            .history_size(history)
            .max_publishers(4)
            .max_subscribers(8)
            .open_or_create()
        )
        return (
            svc.publisher_builder()
            .initial_max_slice_len(1 << 16)
            .allocation_strategy(iox2.AllocationStrategy.PowerOfTwo)
            .backpressure_strategy(iox2.BackpressureStrategy.RetryUntilDelivered)
            .create()
        )

    @staticmethod
    def _send(publisher, header: FrameHeader, payload: bytes):
        sample = publisher.loan_slice_uninit(max(len(payload), 1) if payload else 0)
        ctypes.memmove(sample.user_header_ptr, ctypes.byref(header), ctypes.sizeof(header))
        if payload:
            ctypes.memmove(sample.payload_ptr, payload, len(payload))
        sample.assume_init().send()

    def _notify(self, event_id: int):
        self.notifier.notify_with_custom_event_id(iox2.EventId.new(event_id))

    def publish_scene(self, means, scales, rotations_wxyz, opacities, sh, sequence: int = 0):
        """Gaussians as float32 arrays: means (N,3), scales (N,3) standard deviations,
        rotations (N,4) unit (w,x,y,z), opacities (N,) in [0,1], sh (N,K,3)."""
        n = means.shape[0]
        k = sh.shape[1]
        degree = {1: 0, 4: 1, 9: 2, 16: 3}[k]
        parts = [means, scales, rotations_wxyz, opacities, sh]
        payload = b"".join(np.ascontiguousarray(p, dtype="<f4").tobytes() for p in parts)
        h = FrameHeader(magic=MAGIC, version=VERSION, kind=KIND_SCENE, sequence=sequence,
                        payload_len=len(payload), count=n, aux=degree)
        self._send(self.scene, h, payload)
        self._notify(EVENT_SCENE)

    def publish_view(self, sequence: int, width: int, height: int, K, world_to_camera, rgb=None, depth=None):
        """One camera: K = (fx, fy, cx, cy) in pixels (pixel centres at +0.5),
        world_to_camera a 3x4 [R|t] in OpenCV axes; optional rgb (H,W,3) uint8 and depth
        (H,W) float32 camera z (0 = invalid). Without depth, anygs2mesh renders the priors."""
        planes, payload = 0, b""
        if depth is not None:
            if rgb is not None:
                planes |= PLANE_RGB8
                payload += np.ascontiguousarray(rgb, dtype=np.uint8).tobytes()
            planes |= PLANE_DEPTH_F32
            payload += np.ascontiguousarray(depth, dtype="<f4").tobytes()
        h = FrameHeader(magic=MAGIC, version=VERSION, kind=KIND_VIEW, sequence=sequence,
                        payload_len=len(payload), width=width, height=height, planes=planes)
        h.intrinsics[:] = [float(v) for v in K]
        h.world_to_camera[:] = [float(v) for v in np.asarray(world_to_camera, dtype=np.float64).reshape(12)]
        # Credit flow control: keep at most WINDOW views in flight (sent, not yet processed).
        self._poll_server()
        while self.sent >= self.processed + WINDOW:
            time.sleep(0.002)
            self._poll_server()
        self._send(self.views, h, payload)
        self.sent += 1
        self._notify(EVENT_VIEW)

    def end(self, timeout_s: float = 60.0) -> bool:
        """Signals the end of the stream and waits until anygs2mesh has processed every
        view (a process that exits right away would take undelivered samples with it).
        Raises ServerGone when the server's heartbeat stops."""
        self._notify(EVENT_END)
        deadline = time.time() + timeout_s
        while time.time() < deadline:
            self._poll_server()
            for ev in self.listener.timed_wait(iox2.Duration.from_millis(50)):
                if ev.id.as_value == EVENT_END_ACK:
                    return True
        return False


def read_inria_ply(path: str):
    """A small reader for binary little-endian INRIA 3DGS PLYs (what trainers write)."""
    data = open(path, "rb").read()
    end = data.index(b"end_header\n") + len(b"end_header\n")
    header = data[:end].decode().splitlines()
    props, n = [], 0
    for line in header:
        t = line.split()
        if t[:2] == ["element", "vertex"]:
            n = int(t[2])
        elif t and t[0] == "property":
            assert t[1] == "float", "this example reads float PLYs only"
            props.append(t[2])
    arr = np.frombuffer(data, dtype="<f4", count=n * len(props), offset=end).reshape(n, len(props))
    col = {p: arr[:, i] for i, p in enumerate(props)}
    means = np.stack([col["x"], col["y"], col["z"]], 1)
    scales = np.exp(np.stack([col[f"scale_{i}"] for i in range(3)], 1))
    q = np.stack([col[f"rot_{i}"] for i in range(4)], 1)
    q = q / np.linalg.norm(q, axis=1, keepdims=True)
    opac = 1.0 / (1.0 + np.exp(-col["opacity"]))
    rest = sorted((p for p in props if p.startswith("f_rest_")), key=lambda p: int(p[7:]))
    k = 1 + len(rest) // 3
    sh = np.zeros((n, k, 3), np.float32)
    sh[:, 0] = np.stack([col[f"f_dc_{i}"] for i in range(3)], 1)
    for c in range(3):
        for j in range(k - 1):
            sh[:, 1 + j, c] = col[rest[c * (k - 1) + j]]
    return means, scales, q, opac, sh


def read_inria_cameras(path: str):
    """INRIA cameras.json: camera-to-world rotation rows and centre -> K, world_to_camera."""
    out = []
    for c in json.load(open(path)):
        r = np.array(c["rotation"], np.float64)  # camera-to-world
        t = -r.T @ np.array(c["position"], np.float64)
        w2c = np.concatenate([r.T, t[:, None]], 1)
        k = (c["fx"], c["fy"], c.get("cx", c["width"] / 2), c.get("cy", c["height"] / 2))
        out.append((c["width"], c["height"], k, w2c))
    return out


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--service", default="anygs2mesh")
    ap.add_argument("--scene", required=True, help="INRIA 3DGS PLY (binary little endian, float properties)")
    ap.add_argument("--cameras", required=True, help="INRIA cameras.json")
    ap.add_argument("--rate", type=float, default=0.0, help="views per second (0: as fast as accepted)")
    args = ap.parse_args()
    pub = Publisher(args.service)
    time.sleep(0.5)  # let the subscriber connect
    try:
        pub.publish_scene(*read_inria_ply(args.scene))
        cams = read_inria_cameras(args.cameras)
        for i, (w, h, k, w2c) in enumerate(cams):
            pub.publish_view(i, w, h, k, w2c)
            if args.rate > 0:
                time.sleep(1.0 / args.rate)
        acked = pub.end()
    except ServerGone as e:
        print(f"error: {e}", file=sys.stderr)
        sys.exit(3)
    print(f"published a scene and {len(cams)} views on '{args.service}'"
          f"{'' if acked else ' (no acknowledgement of the end)'}", file=sys.stderr)


if __name__ == "__main__":
    main()
