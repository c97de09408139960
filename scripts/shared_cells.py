#!/usr/bin/env python3
"""Median level-0 cells and bytes per frame a sweep's partners sent, per variant,
and the share of their messages that carried camera features.

Reads every run's frames.json and report.json under a `v2x sweep` output
directory (DIR/<variant>/<grid value>/seed_<world>/) and prints, per variant
and grid value, the median number of map cells in the partners' messages,
the median over runs of each run's mean bytes per frame on the air, and
the share of the partners' messages that carried camera features (runs
from before frames.json recorded it count as without).

Usage: scripts/shared_cells.py out/sweeps/auto_2mbps_20worlds
"""
import json
import statistics
import sys
from pathlib import Path

root = Path(sys.argv[1])
print("| variant | grid value | worlds | median cells sent | share of the map | median bytes per frame | messages with camera features |")
print("|---|---|---|---|---|---|---|")
for variant in sorted(p for p in root.iterdir() if p.is_dir()):
    for value in sorted(p for p in variant.iterdir() if p.is_dir()):
        cells, full, sizes, with_cameras = [], 0, [], []
        runs = sorted(value.glob("seed_*")) or [value]
        for run in runs:
            frames = run / "frames.json"
            if not frames.exists():
                continue
            report = json.loads((run / "report.json").read_text())
            sizes.append(report["bytes_on_air"]["per_frame"])
            # Partners put bytes on the air; the ego's own map stays local (and is dense).
            on_air = report["bytes_on_air"]["per_link"]
            for fr in json.loads(frames.read_text()):
                for s in fr["senders"]:
                    m = s.get("bev_map")
                    if not m:
                        continue
                    if on_air.get(s["agent"], 0) > 0:
                        cells.append(m["cells"])
                        with_cameras.append(bool(s.get("camera_features")))
                    else:
                        full = max(full, m["cells"])
        if not cells or not full:
            continue
        c = statistics.median(cells)
        cams = sum(with_cameras) / len(with_cameras)
        print(f"| {variant.name} | {value.name} | {len(runs)} | {c:.0f} | {c / full:.4f} | {statistics.median(sizes):.0f} | {cams:.2f} |")
