"""Rebuild anygs2mesh's mesh from its iceoryx2 mesh updates, the way a viewer or a robot
would consume it (dependencies: PyPI `iceoryx2` and `numpy` only).

`anygs2mesh serve --service NAME` publishes on `NAME/mesh` (schemas/README.md, "Mesh
regions"): after every view the regions whose triangles changed (kind 4), a keyframe with
every region every 16 updates or when a client asks (event 6), and the final update
flagged FINAL (then event 7). This client applies keyframes whole and deltas in order,
asks for a keyframe when it joins late or sees a gap, and writes the rebuilt mesh.

    anygs2mesh serve --service demo -o mesh.ply &
    python examples/mesh_subscriber.py --service demo --out live.ply &
    python examples/trainer_publisher.py --service demo --scene ... --cameras ...
"""

import argparse
import ctypes
import struct
import sys
import time

import numpy as np
import iceoryx2 as iox2

from trainer_publisher import MAGIC, VERSION, FrameHeader, open_events

KIND_MESH_REGIONS = 4
MESH_KEYFRAME, MESH_FINAL = 1, 2
EVENT_KEYFRAME_REQUEST, EVENT_FINAL_MESH = 6, 7


def decode_regions(h: FrameHeader, payload: bytes):
    """-> (update, keyframe, final, [(key, positions (V,3) f32, triangles (T,3) u32, colours (V,3) u8)])."""
    if h.magic != MAGIC or h.version != VERSION or h.kind != KIND_MESH_REGIONS:
        raise ValueError(f"not a mesh-regions sample (magic {h.magic:#x}, version {h.version}, kind {h.kind})")
    if h.payload_len != len(payload):
        raise ValueError(f"payload_len {h.payload_len} but {len(payload)} bytes")
    regions, at = [], 0
    for r in range(h.count):
        if at + 20 > len(payload):
            raise ValueError(f"region {r}: header cut at byte {at}")
        x, y, z, v, t = struct.unpack_from("<iiiII", payload, at)
        at += 20
        need = 12 * v + 12 * t + 3 * v
        if at + need > len(payload):
            raise ValueError(f"region {r}: data cut at byte {at}")
        pos = np.frombuffer(payload, "<f4", 3 * v, at).reshape(v, 3)
        at += 12 * v
        tri = np.frombuffer(payload, "<u4", 3 * t, at).reshape(t, 3)
        at += 12 * t
        col = np.frombuffer(payload, np.uint8, 3 * v, at).reshape(v, 3)
        at += 3 * v
        at += -at % 4  # padding to 4 bytes
        if t and tri.max() >= v:
            raise ValueError(f"region {r}: triangle index out of range")
        regions.append(((x, y, z), pos, tri, col))
    update = h.width | (h.height << 32)
    return update, bool(h.aux & MESH_KEYFRAME), bool(h.aux & MESH_FINAL), regions


class MeshClient:
    def __init__(self, name: str):
        iox2.set_log_level_from_env_or(iox2.LogLevel.Error)
        self.node = iox2.NodeBuilder.new().create(iox2.ServiceType.Ipc)
        svc = (
            self.node.service_builder(iox2.ServiceName.new(f"{name}/mesh"))
            .publish_subscribe(iox2.Slice[ctypes.c_uint8])
            .user_header(FrameHeader)
            .enable_safe_overflow(True)
            .subscriber_max_buffer_size(64)
            .history_size(0)
            .max_publishers(4)
            .max_subscribers(8)
            .open_or_create()
        )
        self.sub = svc.subscriber_builder().create()
        self.notifier = open_events(self.node, name).notifier_builder().create()
        self.regions = {}  # key -> (positions, triangles, colours)
        self.at = None  # the update the mesh equals, once synchronised
        self.final = False
        self.asked = 0.0

    def request_keyframe(self):
        if time.monotonic() - self.asked > 0.5:
            self.notifier.notify_with_custom_event_id(iox2.EventId.new(EVENT_KEYFRAME_REQUEST))
            self.asked = time.monotonic()

    def poll(self) -> int:
        """Applies every sample received so far; returns how many were applied."""
        applied = 0
        while True:
            s = self.sub.receive()
            if s is None:
                return applied
            h = FrameHeader.from_buffer_copy(s.user_header().contents)
            view = s.payload()
            payload = ctypes.string_at(view.as_ptr(), view.len())
            update, keyframe, final, regions = decode_regions(h, payload)
            if keyframe:
                self.regions = {}
            elif update != (0 if self.at is None else self.at + 1):
                if self.at is not None and update <= self.at:
                    continue  # already part of the keyframe we hold
                self.at = None  # a gap, or a late join: wait for a keyframe
                self.request_keyframe()
                continue
            for key, pos, tri, col in regions:
                if len(tri):
                    self.regions[key] = (pos.copy(), tri.copy(), col.copy())
                else:
                    self.regions.pop(key, None)
            self.at, self.final = update, self.final or final
            applied += 1

    def mesh(self):
        """All regions welded by exact vertex position -> (positions, triangles, colours)."""
        ids, pos, col, tris = {}, [], [], []
        for key in sorted(self.regions):
            p, t, c = self.regions[key]
            remap = np.empty(len(p), np.int64)
            for i, (v, cc) in enumerate(zip(p, c)):
                k = v.tobytes()
                if k not in ids:
                    ids[k] = len(pos)
                    pos.append(v)
                    col.append(cc)
                remap[i] = ids[k]
            tris.append(remap[t])
        if not pos:
            return np.zeros((0, 3), np.float32), np.zeros((0, 3), np.int64), np.zeros((0, 3), np.uint8)
        return np.array(pos, np.float32), np.concatenate(tris), np.array(col, np.uint8)


def write_ply(path: str, pos, tri, col):
    with open(path, "wb") as f:
        f.write(f"ply\nformat binary_little_endian 1.0\nelement vertex {len(pos)}\n"
                "property float x\nproperty float y\nproperty float z\n"
                "property uchar red\nproperty uchar green\nproperty uchar blue\n"
                f"element face {len(tri)}\nproperty list uchar int vertex_indices\nend_header\n".encode())
        v = np.zeros(len(pos), dtype=[("p", "<f4", 3), ("c", "u1", 3)])
        v["p"], v["c"] = pos, col
        f.write(v.tobytes())
        t = np.zeros(len(tri), dtype=[("n", "u1"), ("i", "<i4", 3)])
        t["n"], t["i"] = 3, tri
        f.write(t.tobytes())


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--service", default="anygs2mesh")
    ap.add_argument("--out", help="write the rebuilt mesh here (PLY) when the final update arrives")
    ap.add_argument("--timeout", type=float, default=120.0, help="give up after this many seconds")
    ap.add_argument("--join", action="store_true", help="ask for a keyframe at once (joining a running session)")
    args = ap.parse_args()
    c = MeshClient(args.service)
    if args.join:
        c.request_keyframe()
    deadline = time.monotonic() + args.timeout
    while not c.final and time.monotonic() < deadline:
        if c.poll() == 0:
            time.sleep(0.005)
    if not c.final:
        print("error: no final mesh update before the timeout", file=sys.stderr)
        sys.exit(1)
    pos, tri, col = c.mesh()
    print(f"rebuilt {len(tri)} triangles in {len(c.regions)} regions at update {c.at}", file=sys.stderr)
    if args.out:
        write_ply(args.out, pos, tri, col)


if __name__ == "__main__":
    main()
