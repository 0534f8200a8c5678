"""Are the presets monotone in error? (python -m bench.presets)

Bakes draft, default and high on bench.run's full-sweep scenes (the same lattices, 4^3 probes)
and scores each against the path-traced ground truth at the probes it captured (bench/reference.py,
cached per probe like bench.run's), in one run: `monotone` is draft >= default >= high in
sh_rel_err, `monotone_within_noise` the same where a denser preset may exceed a sparser one by at
most the reference's own noise (gt_rel_noise: two presets that both reach the reference's noise
floor tie, furnace_box's three at 0.09% against 0.087% of noise). Also records each bake's
binding-budget warnings and band-0 ratio (probebake / reference over lit probes), which is where a
bias shows. Writes bench/results/presets.json.
Options: --scenes a,b (default: every bench scene), --gt-rays N (default 524288: at 65536 the
reference's noise, 0.3-0.6%, was larger than the gaps between presets).
"""

from __future__ import annotations

import argparse
import json
import os
import sys
from pathlib import Path

import numpy as np

from bench import metrics
from bench.provenance import provenance

RESULTS = Path(__file__).parent / "results"
SOURCE = provenance()   # taken at import: before a run rewrites the tracked result files
PRESETS = ("draft", "default", "high")


def measure(case, gt_rays: int) -> dict:
    from bench import reference as R
    from bench import run as B

    bake = B.load_bake_api()
    row: dict = {"scene": case.name, "triangles": int(case.scene.triangle_count), "gt_rays": gt_rays, "presets": {}}
    for preset in PRESETS:
        b = B.run_bake(bake, case, preset, {})
        pos = b["positions"][b["valid"]]
        gt = R.ground_truth_sh(case.scene, pos, gt_rays)
        sh = b["sh"][b["valid"]]
        lit = np.linalg.norm(gt.sh.reshape(len(sh), -1), axis=1) > 1e-6
        row["presets"][preset] = {
            "seconds": round(b["seconds"], 2), "probes": int(len(pos)),
            "sh_rel_err": metrics.sh_rel_err(sh, gt.sh), "gt_rel_noise": gt.rel_noise,
            "band0_ratio": float(sh[lit, 0].sum() / gt.sh[lit, 0].sum()) if lit.any() else None,
            "binding_settings": sorted({w.get("setting") for w in b["stats"].get("warnings", []) if w.get("setting")})}
        err = row["presets"][preset]["sh_rel_err"]
        print(f"{case.name:>20} {preset:>8} {b['seconds']:7.1f} s  sh_rel_err {err:.3e}"
              f"  (reference noise {gt.rel_noise:.1e})", flush=True)
    e = [row["presets"][p]["sh_rel_err"] for p in PRESETS]
    noise = max(row["presets"][p]["gt_rel_noise"] for p in PRESETS)
    row["monotone"] = bool(e[0] >= e[1] >= e[2])
    row["monotone_within_noise"] = bool(e[1] <= e[0] + noise and e[2] <= e[1] + noise)
    return row


def main(argv: list[str] | None = None) -> int:
    from bench import run as B

    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--scenes", default="", help="comma-separated bench scenes (default: all)")
    parser.add_argument("--gt-rays", type=int, default=1 << 19)
    parser.add_argument("--out", default=str(RESULTS / "presets.json"))
    args = parser.parse_args(argv)
    names = [n for n in args.scenes.split(",") if n]
    cases = B.build_cases(B.FULL, set(names) if names else None)
    rows = [measure(c, args.gt_rays) for c in cases]
    out = {**SOURCE, "bench": "presets", "load_average": list(os.getloadavg()), "rows": rows}
    Path(args.out).write_text(json.dumps(out, indent=1) + "\n")
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
