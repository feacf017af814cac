"""A worker's own Python per batch beside the matching: decode, match, reply and encode, per request.

    python bench/worker_overhead.py --map maps/builtin-floor-s0-g0.8
    python bench/worker_overhead.py --map DIR --device cuda:0 --batches 1,16,64,256

What a worker does with a batch, stage by stage, without Zenoh: the requests' payloads decoded
(``wire.decode_request``: checks, arrays), one ``Matcher.match`` over the batch, and the replies
built (``result_reply``) and encoded (``wire.encode_reply``). Requests are realistic frames of the
map's own model (the default camera, ``realistic`` simulated images, edges with orientation)
at drivable poses: narrowed (m_d 0.3 m, m_theta 0.15 rad around the truth) at each batch size,
global at batches up to 16. The share of the batch that is not ``match`` is what a faster kernel
leaves behind. Median of ``--repeat`` batches; prints a table last, ``--json`` writes the rows.
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
sys.path.insert(0, str(Path(__file__).resolve().parent))

import warp as wp  # noqa: E402
from cpu_threads import frames_of  # noqa: E402

from fleet import wire  # noqa: E402
from fleet.mapdb import open_map  # noqa: E402
from fleet.query import SearchWindow  # noqa: E402
from matcher_worker import Matcher, result_reply  # noqa: E402


def stage_times(matcher: Matcher, payloads: list[bytes], *, narrowed: bool) -> dict[str, float]:
    """Seconds of each stage of one batch of ``payloads``."""
    wp.synchronize()
    t0 = time.perf_counter()
    requests = [wire.decode_request(p) for p in payloads]
    t1 = time.perf_counter()
    results = matcher.match([r.query for r in requests], [r.window for r in requests] if narrowed else None,
                            top_k=max(r.top_k for r in requests))
    wp.synchronize()
    t2 = time.perf_counter()
    replies = [result_reply(r, m, worker_id="w0", match_ms=(t2 - t1) * 1e3, total_ms=(t2 - t0) * 1e3,
                            batch=len(requests)) for r, m in zip(requests, results)]
    t3 = time.perf_counter()
    encoded = [wire.encode_reply(reply) for reply in replies]
    t4 = time.perf_counter()
    assert all(encoded)
    return {"decode": t1 - t0, "match": t2 - t1, "reply": t3 - t2, "encode": t4 - t3}


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--map", type=Path, required=True)
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--batches", default="1,16,64,256", help="narrowed batch sizes (global: those up to 16)")
    parser.add_argument("--frames", type=int, default=32, help="distinct frames, repeated to fill a batch")
    parser.add_argument("--repeat", type=int, default=3)
    parser.add_argument("--json", type=Path)
    args = parser.parse_args()
    wp.config.quiet = True
    wp.init()
    db = open_map(args.map, verify=False)
    frames = frames_of(db, args.frames, seed=0)
    if not frames:
        parser.error(f"no frame of {args.map} had enough edges")
    matcher = Matcher(db, device=args.device)
    device = wp.get_device(args.device).name
    print(f"{args.map.name}: {db.template_count} templates on {device}, {len(frames)} frames", flush=True)
    rows = []
    for search in ("narrowed", "global"):
        for batch in [int(b) for b in args.batches.split(",")]:
            if search == "global" and batch > 16:
                continue
            chosen = [frames[i % len(frames)] for i in range(batch)]
            payloads = [wire.encode_request(wire.LocalizeRequest(
                f"r{i}", db.map_id, i, 0, query,
                window=SearchWindow(float(p[0]), float(p[1]), float(p[2]), 0.3, 0.15) if search == "narrowed" else None))
                for i, (query, p) in enumerate(chosen)]
            stage_times(matcher, payloads, narrowed=search == "narrowed")  # warm
            runs = [stage_times(matcher, payloads, narrowed=search == "narrowed") for _ in range(args.repeat)]
            ms = {k: 1e3 * statistics.median(r[k] for r in runs) / batch for k in runs[0]}
            total = sum(ms.values())
            rows.append({"search": search, "batch": batch, **{f"{k}_ms": v for k, v in ms.items()},
                         "total_ms": total, "outside_match": 1 - ms["match"] / total})
            print(f"{search} batch {batch}: {total:.3f} ms per request, {rows[-1]['outside_match']:.0%} outside "
                  f"the match", flush=True)
    if args.json:
        args.json.write_text(json.dumps({"device": device, "map": str(args.map), "templates": db.template_count,
                                         "rows": rows}, indent=2) + "\n")
    print(f"\nA worker's stages per request on {device} ({args.map.name}, {db.template_count} templates, "
          f"median of {args.repeat})")
    print("| search | batch | decode ms | match ms | reply ms | encode ms | total ms | outside the match |")
    print("|---|---:|---:|---:|---:|---:|---:|---:|")
    for r in rows:
        print(f"| {r['search']} | {r['batch']} | {r['decode_ms']:.4f} | {r['match_ms']:.4f} | {r['reply_ms']:.4f} | "
              f"{r['encode_ms']:.4f} | {r['total_ms']:.4f} | {r['outside_match']:.1%} |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
