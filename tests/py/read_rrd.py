"""Decodes an anygs2mesh .rrd with the Rerun Python SDK (PyPI rerun-sdk, the viewer's own
reader) and prints a JSON summary: stores, entity paths with their row counts, the
blueprint's entities, and the total vertices/triangles of the mesh regions' last rows."""

import json
import sys

import rerun as rr
from rerun.experimental import RrdReader


def main(path: str):
    reader = RrdReader(path)
    recs, bps = reader.recordings(), reader.blueprints()
    # A region's state at the end is its row with the latest `view` time (ties: the latest
    # row id, which Rerun makes monotonic). The reader yields chunks in no time order, so
    # "the last chunk read" is not "the last row logged".
    rows, last = {}, {}
    for chunk in reader.stream(store=recs[0]).to_chunks():
        e = chunk.entity_path
        rows[e] = rows.get(e, 0) + chunk.num_rows
        if not e.startswith("/world/mesh/"):
            continue
        batch = chunk.to_record_batch()
        names = batch.schema.names
        views = batch.column("view").cast("int64").to_pylist()
        row_ids = batch.column("rerun.controls.RowId").to_pylist()
        pos = [n for n in names if n.endswith("Mesh3D:vertex_positions")]
        idx = [n for n in names if n.endswith("Mesh3D:triangle_indices")]
        cleared = any("Clear" in n for n in names)
        for i in range(batch.num_rows):
            if pos and idx:
                p, t = batch.column(pos[0])[i], batch.column(idx[0])[i]
                counts = (len(p.values) if p.is_valid else 0, len(t.values) if t.is_valid else 0)
            elif cleared:
                counts = (0, 0)
            else:
                continue
            key = (views[i], row_ids[i])
            if e not in last or key > last[e][0]:
                last[e] = (key, counts)
    last = {e: counts for e, (_, counts) in last.items()}
    bp_entities = set()
    for b in bps:
        for chunk in reader.stream(store=b).to_chunks():
            bp_entities.add(chunk.entity_path)
    print(json.dumps({
        "sdk": rr.__version__,
        "recordings": len(recs),
        "blueprints": len(bps),
        "rows": rows,
        "blueprint_entities": sorted(bp_entities),
        "mesh_regions": len([v for v in last.values() if v[1] > 0]),
        "vertices": sum(v[0] for v in last.values()),
        "triangles": sum(v[1] for v in last.values()),
    }))


if __name__ == "__main__":
    main(sys.argv[1])
