"""Write the README's benchmark tables from bench/results/*.json (no hand-typed figures).

`python -m bench.readme_tables` replaces every block between `<!-- bench:NAME -->` and
`<!-- /bench:NAME -->` in README.md with the table made from bench/results/NAME.json, headed
by the commit the file records (and "tree had code changes" when it says so). A result file
that is missing or records no commit gives a line saying so instead of figures.
`--check` exits 1 when README.md is not what the result files give (for CI or a hook).
"""

from __future__ import annotations

import argparse
import importlib
import json
import re
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
RESULTS = ROOT / "bench" / "results"
BLOCK = re.compile(r"(<!-- bench:(\w+) -->\n)(.*?)(<!-- /bench:\2 -->)", re.S)


def _pct(x: float, digits: int = 1) -> str:
    return f"{100 * x:.{digits}f}%"


COMMANDS = {"quick": "bench.run --quick", "large_scene_1m": "bench.large_scene --spacing 1",
            "transport_cost_origins": "bench.transport_cost --before CHECKOUT_AT_293a5a1 "
                                      "--out bench/results/transport_cost_origins.json"}


def _command(name: str) -> str:
    return f"python -m {COMMANDS.get(name, 'bench.' + name)}"


def _source(name: str, data: dict) -> str | None:
    commit = data.get("commit") or (data.get("provenance") or {}).get("commit")
    if not commit:
        return None
    dirty = " (the tree had uncommitted code changes)" if data.get("dirty") else ""
    return f"From `bench/results/{name}.json`, commit `{commit[:10]}`{dirty}."


def quick(data: dict) -> str:
    lines = ["| scene | method | setting | seconds | sh_rel_err | irr_rel_rms | max_probe_err |",
             "|---|---|---|---|---|---|---|"]
    for r in data["rows"]:
        if r.get("sh_rel_err") is None:
            continue
        lines.append(f"| {r['scene']} | {r['method']} | {r['setting']} | {r['seconds']:.2f} | "
                     f"{_pct(r['sh_rel_err'], 2)} | {_pct(r['irr_rel_rms'], 2)} | {_pct(r['max_probe_err'])} |")
    summaries = data.get("scenes", {})
    if summaries:   # issue 12's figure: the time each method needs for sh_rel_err <= 2% (and 1%), and their ratio
        lines += ["", "| scene | probebake s at <= 2% (setting) | Mitsuba s at <= 2% | ratio at 2% | ratio at 1% |",
                  "|---|---|---|---|---|"]
        for name, v in summaries.items():
            if "time_ratio_at_2pct" not in v:
                continue
            one = v.get("time_ratio_at_1pct")
            lines.append(f"| {name} | {v['probebake_seconds_at_2pct']:.2f} ({v['probebake_setting_at_2pct']}) | "
                         f"{v['mitsuba_seconds_at_2pct']:.3f} | **{v['time_ratio_at_2pct']:.2f}** | "
                         f"{'-' if one is None else f'{one:.2f}'} |")
    return "\n".join(lines)


def scaling(data: dict) -> str:
    lines = ["| method | setting | probes | seconds | sh_rel_err | irr_rel_rms | max_probe_err |",
             "|---|---|---|---|---|---|---|"]
    for r in data["rows"]:
        if "method" not in r:
            continue
        lines.append(f"| {r['method']} | {r['setting']} | {r['probes']} | {r['seconds']:.2f} | "
                     f"{_pct(r['sh_rel_err'], 2)} | {_pct(r['irr_rel_rms'], 2)} | {_pct(r['max_probe_err'])} |")
    for err, s in sorted(data.get("summary", {}).items(), key=lambda kv: -float(kv[0])):
        if s.get("ratio") is not None:
            lines.append(f"\nAt sh_rel_err {_pct(float(err))}: probebake {s['probebake_s']:.2f} s, Mitsuba "
                         f"{s['mitsuba_s']:.2f} s (log-interpolated): ratio **{s['ratio']:.2f}**.")
    return "\n".join(lines)


def leak(data: dict) -> str:
    variants = ("none", "sh", "octahedral")
    keys = sorted({(r["wall"], r["spacing"], r["layout"]) for r in data["rows"]},
                  key=lambda k: (k[0] != "2cm", k[1], k[2]))
    lines = ["| wall | spacing | layout | leak: no visibility | leak: SH depth | leak: octahedral | "
             "lit error: none / SH / octahedral |", "|---|---|---|---|---|---|---|"]
    for key in keys:
        g = {r["variant"]: r for r in data["rows"] if (r["wall"], r["spacing"], r["layout"]) == key}
        if not all(v in g for v in variants):
            continue
        leaks = " | ".join(_pct(g[v]["leak_ratio"], 4) for v in variants)
        lines.append(f"| {key[0]} | {key[1]} m | {key[2]} | {leaks} | "
                     + " / ".join(_pct(g[v]["lit_err"]) for v in variants) + " |")
    return "\n".join(lines)


def preview_error(data: dict) -> str:
    lines = ["| scene | image_rel_mse (tonemapped) | hdr_rel_err (linear) | mean FLIP (LDR) |",
             "|---|---|---|---|"]
    for r in data["rows"]:
        lines.append(f"| {r['scene']} | {r['image_rel_mse']:.2g} | {_pct(r['hdr_rel_err'])} | {r['mean_flip']:.3f} |")
    return "\n".join(lines)


def large_scene(data: dict) -> str:
    err = data.get("sh_rel_err")
    ref = data.get("mitsuba_16k") or {}
    lines = ["| scene | triangles | probes | bake seconds | of which transport / capture | peak RSS | cache points | "
             "sh_rel_err | Mitsuba 16k rays/probe |", "|---|---|---|---|---|---|---|---|---|"]
    rss = data.get("bake_peak_rss_bytes") or data.get("peak_rss_bytes") or 0
    mitsuba = ref.get("sh_rel_err") if isinstance(ref, dict) else None
    t = data.get("timings") or {}
    split = f"{t.get('cache', 0) + t.get('direct', 0) + t.get('transport', 0):.0f} / {t.get('capture', 0):.0f}"
    lines.append(f"| {data.get('scene', 'sponza')} | {data.get('triangles', 0):,} | "
                 f"{data.get('probes_captured', '-')} | {data.get('seconds', 0):.0f} | {split} | "
                 f"{rss / 2**30:.2f} GiB | {data.get('cache_points', '-')} | "
                 f"{_pct(err) if err is not None else '-'} | {_pct(mitsuba) if mitsuba is not None else '-'} |")
    for v in data.get("variants") or []:   # the same bake with settings overridden, each in its own process
        t = v.get("timings") or {}
        split = f"{t.get('cache', 0) + t.get('direct', 0) + t.get('transport', 0):.0f} / {t.get('capture', 0):.0f}"
        rss = v.get("bake_peak_rss_bytes") or v.get("peak_rss_bytes") or 0
        lines.append(f"| + {json.dumps(v.get('settings') or {})} | | | {v.get('seconds', 0):.0f} | {split} | "
                     f"{rss / 2**30:.2f} GiB | {v.get('cache_points', '-')} | {_pct(v['sh_rel_err'])} | |")
    return "\n".join(lines)


def preview_volumes(data: dict) -> str:
    lines = ["| lookup | volumes | blend distance | lighting ms | x one volume |", "|---|---|---|---|---|"]
    for r in data["rows"]:
        lines.append(f"| {r['lookup']} | {r['volumes']} | {r.get('blend_distance', 0)} | {r['lighting_ms']:.0f} | "
                     f"{r['ratio_to_1']:.2f} |")
    return "\n".join(lines)


def rays(data: dict) -> str:
    lines = ["| scene | triangles | GL compute (M rays/s) | Embree (M rays/s) | same closest hit |",
             "|---|---|---|---|---|"]
    for r in data["rows"]:
        lines.append(f"| {r['scene']} | {r['triangles']:,} | {r['gl_mrays_per_s']:.2f} | "
                     f"{r['embree_mrays_per_s']:.2f} | {_pct(r['agreement'])} |")
    return "\n".join(lines)


def capture(data: dict) -> str:
    lines = ["| scene | triangles | probes | raster ms/probe | rays (Embree) ms/probe | rays (GL compute) ms/probe | "
             "raster SH err | rays SH err | rays vs raster | `auto` picks |",
             "|---|---|---|---|---|---|---|---|---|---|"]
    for r in data["rows"]:
        m = r["methods"]
        lines.append(f"| {r['scene']} | {r['triangles']:,} | {r['probes']} | {m['raster']['ms_per_probe']:.1f} | "
                     f"{m['rays']['ms_per_probe']:.1f} | {m['rays_gl']['ms_per_probe']:.1f} | "
                     f"{m['raster']['sh_rel_err']:.2e} | {m['rays']['sh_rel_err']:.2e} | "
                     f"{m['rays']['vs_raster']:.1e} | {r['auto_picks']} |")
    return "\n".join(lines)


def presets(data: dict) -> str:
    lines = ["| scene | draft | default | high | monotone | within the reference's noise | high's band-0 ratio | "
             "reference noise |", "|---|---|---|---|---|---|---|---|"]
    for r in data["rows"]:
        p = r["presets"]
        cells = " | ".join(f"{_pct(p[k]['sh_rel_err'], 2)} ({p[k]['seconds']:.0f} s)"
                           for k in ("draft", "default", "high"))
        within = r.get("monotone_within_noise")
        lines.append(f"| {r['scene']} | {cells} | {'yes' if r['monotone'] else 'NO'} | "
                     f"{'-' if within is None else 'yes' if within else 'NO'} | "
                     f"{p['high']['band0_ratio']:.4f} | {_pct(p['high']['gt_rel_noise'], 2)} |")
    return "\n".join(lines)


def transport_cost(data: dict) -> str:
    lines = ["| scene | triangles | cache points (before / after) | transport s (before / after) | "
             "us per point (before / after) | us per triangle (before / after) | bake CPU s (before / after) | "
             "sh_rel_err (before / after) |", "|---|---|---|---|---|---|---|---|"]
    before = {r["scene"]: r for r in (data.get("before") or {}).get("rows", [])}

    def pair(b, a, fmt):
        return f"{fmt(b) if b is not None else '-'} / {fmt(a) if a is not None else '-'}"
    for r in data.get("after", {}).get("rows", []):
        b = before.get(r["scene"], {})
        lines.append(f"| {r['scene']} | {r['triangles']:,} | {pair(b.get('cache_points'), r['cache_points'], str)} | "
                     f"{pair(b.get('transport_seconds'), r['transport_seconds'], lambda x: f'{x:.2f}')} | "
                     f"{pair(b.get('us_per_cache_point'), r['us_per_cache_point'], lambda x: f'{x:.0f}')} | "
                     f"{pair(b.get('us_per_triangle'), r['us_per_triangle'], lambda x: f'{x:.0f}')} | "
                     f"{pair(b.get('bake_cpu_seconds'), r.get('bake_cpu_seconds'), lambda x: f'{x:.1f}')} | "
                     f"{pair(b.get('sh_rel_err'), r.get('sh_rel_err'), _pct)} |")
    src = (data.get("before") or {}).get("commit")
    if src:
        lines.append(f"\nBefore: commit `{src[:10]}` ({data['before'].get('source')}).")
    return "\n".join(lines)


def relight(data: dict) -> str:
    lines = ["| scene | triangles | probes | full bake s | relight s | speed-up (wall / CPU) | relight vs full | "
             "sh_rel_err full / relight (reference noise) | light move changed probes by | "
             "bounce matvecs full / relight | capture: kept hits, relight primary rays |",
             "|---|---|---|---|---|---|---|---|---|---|---|"]
    for r in data["rows"]:
        solve = (f"{r['full_matvecs']} ({r['full_solver']}) / {r['relight_matvecs']} ({r['relight_solver']})"
                 if "full_matvecs" in r else "-")
        hits = (f"{r['capture_method']}: {r['kept_hits_bytes'] / 2**20:.1f} MiB, {r['relight_primary_rays']}"
                if "kept_hits_bytes" in r else "-")
        lines.append(f"| {r['scene']} | {r['triangles']:,} | {r['probes']} | {r['full_bake_seconds']:.2f} | "
                     f"{r['relight_seconds']:.2f} | {r['speedup']:.1f}x / {r.get('cpu_speedup', 0):.1f}x | "
                     f"{r['relight_vs_full']:.1e} | "
                     f"{_pct(r['sh_rel_err_full'])} / {_pct(r['sh_rel_err_relight'])} ({_pct(r['gt_rel_noise'])}) | "
                     f"{_pct(r['moved_vs_first'])} | {solve} | {hits} |")
    return "\n".join(lines)


def _own_table(name: str):
    """The builder of a result whose bench module formats its own table (`bench.NAME.format_table`)."""
    def build(data: dict) -> str:
        return importlib.import_module(f"bench.{name}").format_table(data)
    return build


TABLES = {"capture": capture, "presets": presets, "quick": quick, "scaling": scaling, "leak": leak,
          "preview_error": preview_error, "large_scene": large_scene, "large_scene_1m": large_scene,
          "preview_volumes": preview_volumes,
          "rays": rays, "transport_cost": transport_cost, "transport_cost_origins": transport_cost, "relight": relight}
TABLES.update({name: _own_table(name) for name in ("receivers", "auto_budget", "stability", "farm", "sky",
                                                   "memory_estimate", "load", "viewer_exports",
                                                   "target_error", "hardening", "capture_aa")})


def render_block(name: str) -> str:
    path = RESULTS / f"{name}.json"
    if name not in TABLES:
        return f"(no table generator named {name})\n"
    if not path.exists():
        return f"`bench/results/{name}.json` is missing: run `{_command(name)}`.\n"
    data = json.loads(path.read_text())
    source = _source(name, data)
    if source is None:   # figures of unknown code are not shown
        return f"`bench/results/{name}.json` records no commit: rerun `{_command(name)}`.\n"
    return f"{source}\n\n{TABLES[name](data)}\n"


def rewrite(text: str) -> str:
    return BLOCK.sub(lambda m: m.group(1) + render_block(m.group(2)) + m.group(4), text)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--check", action="store_true", help="exit 1 when README.md differs from the results")
    args = parser.parse_args(argv)
    readme = ROOT / "README.md"
    old = readme.read_text()
    new = rewrite(old)
    if args.check:
        return 0 if new == old else 1
    readme.write_text(new)
    print(f"README.md: {len(BLOCK.findall(new))} generated tables")
    return 0


if __name__ == "__main__":
    sys.exit(main())
