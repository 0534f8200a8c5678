"""The `probebake` console script: bake, sample, preview, export, serve (and worker), as in CONTRACT.md.

Bad input (a scene the loader rejects, a bad volume spec, unreadable JSON, a missing file) exits
with status 2 and one line `probebake: error: ...` on stderr, never a traceback.
"""

from __future__ import annotations

import argparse
import json
import math
import signal
import sys
import time
from pathlib import Path
from typing import Any, TextIO

from pydantic import ValidationError

EXIT_BAD_INPUT = 2
EXIT_INTERRUPTED = 130


class InputError(Exception):
    """Bad command-line input: reported in one line, exit status 2."""


# ---- reading inputs ----------------------------------------------------------------------------


def read_json(path: str, what: str) -> Any:
    p = Path(path)
    if not p.is_file():
        raise InputError(f"{what} file not found: {path}")
    try:
        return json.loads(p.read_text(encoding="utf-8-sig"))
    except UnicodeDecodeError:
        raise InputError(f"{what} file {path} is not UTF-8 text") from None
    except json.JSONDecodeError as exc:
        raise InputError(f"{what} file {path} is not valid JSON: {exc}") from None
    except RecursionError:
        raise InputError(f"{what} file {path} is nested too deeply") from None


def _validation_line(exc: ValidationError, where: str) -> str:
    from service.errors import validation_message

    return f"{where}: {validation_message(exc.errors())}"


def read_volumes(arg: str) -> list[dict[str, Any]] | str:
    """`auto`, or a JSON file with a list of volume specs, {"volumes": [...]}, or one spec."""
    from service.models import VolumeSpec

    if arg == "auto":
        return "auto"
    doc = read_json(arg, "volumes")
    if isinstance(doc, dict) and "volumes" in doc:
        doc = doc["volumes"]
    if doc == "auto":
        return "auto"
    if isinstance(doc, dict):
        doc = [doc]
    if not isinstance(doc, list) or not doc:
        raise InputError(f'volumes file {arg} must hold a list of volume specs, {{"volumes": [...]}} or "auto"')
    specs = []
    for i, item in enumerate(doc):
        try:
            specs.append(VolumeSpec.model_validate(item).to_spec())
        except ValidationError as exc:
            raise InputError(_validation_line(exc, f"{arg}: volume {i}")) from None
    return specs


def read_camera(path: str) -> dict[str, Any]:
    from service.models import CameraSpec

    try:
        return CameraSpec.model_validate(read_json(path, "camera")).to_spec()
    except ValidationError as exc:
        raise InputError(_validation_line(exc, f"camera {path}")) from None


def read_settings(path: str | None) -> dict[str, Any] | None:
    if path is None:
        return None
    doc = read_json(path, "settings")
    if not isinstance(doc, dict):
        raise InputError(f"settings file {path} must hold a JSON object")
    return doc


def parse_size(text: str, limit: int = 8192) -> tuple[int, int]:
    try:
        w, h = (int(v) for v in text.lower().split("x"))
    except ValueError:
        raise InputError(f"--size must look like 512x512 (got {text!r})") from None
    if not (0 < w <= limit and 0 < h <= limit):
        raise InputError(f"--size {text}: width and height must be between 1 and {limit}")
    return w, h


def load_points(path: str, what: str):
    import numpy as np

    p = Path(path)
    if not p.is_file():
        raise InputError(f"{what} file not found: {path}")
    try:
        arr = np.load(p, allow_pickle=False)
    except (ValueError, OSError) as exc:
        raise InputError(f"{what} file {path} is not a .npy array: {exc}") from None
    if arr.ndim != 2 or arr.shape[1] != 3:
        raise InputError(f"{what} must have shape (N, 3); {path} has shape {arr.shape}")
    arr = arr.astype(np.float64)
    if not np.isfinite(arr).all():
        raise InputError(f"{what} in {path} hold NaN or Inf")
    return arr


# ---- progress ------------------------------------------------------------------------------------


class Progress:
    """A tqdm bar on a terminal; plain `stage` lines (one per stage change) otherwise."""

    def __init__(self, stream: TextIO | None = None) -> None:
        self.stream = stream or sys.stderr
        self.tty = hasattr(self.stream, "isatty") and self.stream.isatty()
        self.bar = None
        self.stage: str | None = None
        self.t0 = time.monotonic()
        if self.tty:
            from tqdm import tqdm

            self.bar = tqdm(total=1000, file=self.stream, unit="", bar_format="{l_bar}{bar}| {elapsed}<{remaining}")

    def __call__(self, fraction: float, stage: str | None = None) -> None:
        try:
            fraction = min(1.0, max(0.0, float(fraction)))
        except (TypeError, ValueError):
            fraction = 0.0
        if not math.isfinite(fraction):
            fraction = 0.0
        if self.bar is not None:
            if stage is not None and stage != self.stage:
                self.bar.set_description_str(str(stage)[:40])
            self.bar.n = int(round(fraction * 1000))
            self.bar.refresh()
        elif stage != self.stage:
            print(
                f"[{time.monotonic() - self.t0:7.1f}s] {fraction * 100:5.1f}% {stage}",
                file=self.stream,
                flush=True,
            )
        self.stage = stage

    def close(self) -> None:
        if self.bar is not None:
            self.bar.close()


# ---- commands ------------------------------------------------------------------------------------


def _scene_and_out(args: argparse.Namespace) -> tuple[Path, Path]:
    """The SCENE (.glb / .gltf, must exist) and --out (a folder, or nothing yet) of bake and relight."""
    scene_path = Path(args.scene)
    if not scene_path.is_file():
        raise InputError(f"scene file not found: {args.scene}")
    if scene_path.suffix.lower() not in (".glb", ".gltf"):
        raise InputError(f"scene must be a .glb or .gltf file (got {scene_path.name})")
    out_dir = Path(args.out)
    if out_dir.exists() and not out_dir.is_dir():
        raise InputError(f"--out {args.out} exists and is not a directory")
    return scene_path, out_dir


def _report(stats: Any, scene: Any, out_dir: Path, t0: float, cameras: int, verb: str = "baked") -> int:
    """The summary line and the warnings of a finished bake or relight; exit code 0."""
    print(summary_line(stats, scene, out_dir, time.monotonic() - t0, cameras).replace("baked", verb, 1))
    for line in warning_lines(stats):
        print(line)
    return 0


def cmd_bake(args: argparse.Namespace) -> int:
    volumes = read_volumes(args.volumes)
    settings = read_settings(args.settings)
    cameras = [read_camera(c) for c in args.camera or []]
    scene_path, out_dir = _scene_and_out(args)
    asset_dir = None
    if args.environment is not None:
        settings, asset_dir = environment_setting(args.environment, settings)

    from renderer.settings import BakeSettings

    try:
        BakeSettings.from_preset(args.preset, settings)
    except ValueError as exc:
        raise InputError(f"settings{' ' + args.settings if args.settings else ''}: {exc}") from None
    from renderer.scene import load_scene

    interrupted = {"flag": False}

    def on_sigint(_signum, _frame) -> None:
        if interrupted["flag"]:
            raise KeyboardInterrupt
        interrupted["flag"] = True
        print("\nprobebake: stopping after the current batch (Ctrl-C again to abort now)", file=sys.stderr)

    t0 = time.monotonic()
    scene = load_scene(scene_path)
    from renderer.bake import bake_scene

    out_dir.mkdir(parents=True, exist_ok=True)
    progress = Progress()
    previous = signal.signal(signal.SIGINT, on_sigint)
    try:
        stats = bake_scene(
            scene,
            volumes,
            out_dir,
            preset=args.preset,
            settings=settings,
            cameras=cameras or None,
            progress=progress,
            should_cancel=lambda: interrupted["flag"],
            asset_dir=asset_dir,
        )
    except Exception as exc:
        if getattr(exc, "code", None) == "canceled":   # renderer.bake.BakeCanceled
            progress.close()
            print("probebake: bake canceled", file=sys.stderr)
            return EXIT_INTERRUPTED
        raise
    finally:
        signal.signal(signal.SIGINT, previous)
        progress.close()
    return _report(stats, scene, out_dir, t0, len(cameras))


def environment_setting(arg: str, settings: dict[str, Any] | None) -> tuple[dict[str, Any], Path | None]:
    """--environment FILE|r,g,b -> the settings with `environment` set, and the folder its image
    name resolves in. A FILE is read (and checked) here, so a bad image exits 2 before the bake;
    an image spec in --settings keeps its intensity and rotation_deg."""
    settings = dict(settings or {})
    parts = arg.split(",")
    if len(parts) == 3:
        try:
            color = [float(p) for p in parts]
        except ValueError:
            color = None
        if color is not None:
            settings["environment"] = {"color": color}
            return settings, None
    path = Path(arg)
    if not path.is_file():
        raise InputError(f"--environment {arg}: neither r,g,b nor an existing .hdr / .exr file")
    from renderer.environment import read_environment_image

    try:
        read_environment_image(path, arg)
    except ValueError as exc:
        raise InputError(str(exc)) from None
    old = settings.get("environment")
    if not isinstance(old, dict):
        old = {}
    settings["environment"] = {"image": path.name, **{k: old[k] for k in ("intensity", "rotation_deg") if k in old}}
    return settings, path.resolve().parent
def cmd_relight(args: argparse.Namespace) -> int:
    """Bake the scene again reusing an earlier bake's geometry-only state (renderer/relight.py):
    lights, emission strengths and the sky may differ, geometry may not."""
    earlier = _bake_dir(args.dir)
    settings = read_settings(args.settings)
    cameras = [read_camera(c) for c in args.camera or []]
    scene_path, out_dir = _scene_and_out(args)
    if out_dir.resolve() == earlier.resolve():
        raise InputError("--out must be another folder than the earlier bake's")
    from renderer.relight import relight_bake
    from renderer.scene import load_scene
    from renderer.scene_types import SceneError
    from renderer.volumes import VolumeError

    t0 = time.monotonic()
    scene = load_scene(scene_path)
    out_dir.mkdir(parents=True, exist_ok=True)
    progress = Progress()
    try:
        stats = relight_bake(scene, earlier, out_dir, cameras=cameras or None, settings=settings,
                             progress=progress)
    except ValueError as exc:
        if isinstance(exc, SceneError | VolumeError):
            raise
        raise InputError(f"settings: {exc}") from None
    finally:
        progress.close()
    return _report(stats, scene, out_dir, t0, len(cameras), "relit")


def warning_lines(stats: Any) -> list[str]:
    """'warning: ...' per entry of stats.json's `warnings` (budgets that bound, approximations)."""
    items = stats.get("warnings") if isinstance(stats, dict) else None
    if not isinstance(items, list):
        return []
    return [f"warning: {w.get('message', w) if isinstance(w, dict) else w}" for w in items]


def summary_line(stats: Any, scene: Any, out_dir: Path, seconds: float, previews: int) -> str:
    """One human line about a finished bake, from whatever stats.json holds."""
    parts = [f"{getattr(scene, 'triangle_count', '?')} triangles"]
    if isinstance(stats, dict):
        counts = stats.get("probe_states")
        if isinstance(counts, dict):
            total = sum(v for v in counts.values() if isinstance(v, int | float))
            detail = ", ".join(f"{k} {v}" for k, v in counts.items() if isinstance(v, int | float))
            parts.append(f"{int(total)} probes ({detail})")
        volumes = stats.get("volumes")
        if isinstance(volumes, list):
            parts.append(f"{len(volumes)} volume(s)")
        transport = stats.get("transport")
        if isinstance(transport, dict) and "bounces" in transport:
            change = transport.get("last_relative_change")
            tail = f", last change {change:.2g}" if isinstance(change, float) else ""
            parts.append(f"{transport['bounces']} bounces{tail}")
        skipped = stats.get("skipped_volumes")
        if skipped:
            parts.append(f"{len(skipped)} volume(s) skipped")
    if previews:
        parts.append(f"{previews} preview(s)")
    return f"baked {', '.join(parts)} in {seconds:.1f} s -> {out_dir}"


def _bake_dir(path: str) -> Path:
    d = Path(path)
    if not (d / "manifest.json").is_file():
        raise InputError(f"{path} is not a bake output folder (no manifest.json)")
    return d


def cmd_sample(args: argparse.Namespace) -> int:
    import numpy as np

    bake_dir = _bake_dir(args.dir)
    points = load_points(args.points, "points")
    normals = load_points(args.normals, "normals")
    if len(points) != len(normals):
        raise InputError(f"points ({len(points)}) and normals ({len(normals)}) differ in length")
    lengths = np.linalg.norm(normals, axis=1, keepdims=True)
    if (lengths < 1e-12).any():
        raise InputError("normals hold zero vectors")
    from renderer.sampling import sample_irradiance

    try:
        irradiance = np.asarray(sample_irradiance(bake_dir, points, normals / lengths), dtype=np.float32)
    except ValueError as exc:  # the bake folder cannot be sampled (documented bad input)
        raise InputError(f"{args.dir}: {exc}") from None
    np.save(args.out, irradiance)
    print(f"sampled irradiance at {len(points)} points -> {args.out}")
    return 0


def cmd_preview(args: argparse.Namespace) -> int:
    from renderer.preview import check_view, render_preview

    try:
        view = check_view(args.view)
    except ValueError as exc:
        raise InputError(f"--view: {exc}") from None
    if args.out is None and args.hdr is None:
        raise InputError("give --out IMAGE.png, --hdr IMAGE.exr or both")
    for flag, path, suffix in (("--out", args.out, ".png"), ("--hdr", args.hdr, ".exr")):
        if path is not None and Path(path).suffix.lower() != suffix:
            raise InputError(f"{flag} must name a {suffix} file, got {path}")
    bake_dir = _bake_dir(args.dir)
    camera = read_camera(args.camera)
    size = parse_size(args.size)
    try:
        render_preview(
            bake_dir,
            camera,
            size=size,
            out_png=Path(args.out) if args.out else None,
            out_hdr=Path(args.hdr) if args.hdr else None,
            stats_path=Path(args.stats) if args.stats else None,
            view=view,
        )
    except ValueError as exc:  # a bake folder without what the preview needs, a bad camera
        raise InputError(f"{args.dir}: {exc}") from None
    written = " and ".join(str(p) for p in (args.out, args.hdr) if p)
    print(f"preview {size[0]}x{size[1]} ({view}) -> {written}")
    return 0


def cmd_export(args: argparse.Namespace) -> int:
    from renderer.exports import EXPORT_FORMATS, export_bake

    bake_dir = _bake_dir(args.dir)
    if args.format not in EXPORT_FORMATS:
        raise InputError(f"--format must be one of {', '.join(EXPORT_FORMATS)} (got {args.format})")
    out_dir = Path(args.out) if args.out else bake_dir / "exports" / args.format
    if out_dir.exists() and not out_dir.is_dir():
        raise InputError(f"--out {out_dir} exists and is not a directory")
    try:
        result = export_bake(bake_dir, args.format, out_dir)
    except ValueError as exc:
        raise InputError(f"{args.dir}: {exc}") from None
    print(f"exported {args.format}: {', '.join(result.files)} -> {out_dir}")
    for item in result.skipped:
        print(f"warning: volume {item['volume']} not exported: {item['reason']}")
    return 0


def _settings_from(args: argparse.Namespace):
    from service.settings import Settings

    overrides: dict[str, Any] = {}
    if getattr(args, "data", None):
        overrides["data"] = Path(args.data)
    if getattr(args, "host", None):
        overrides["host"] = args.host
    if getattr(args, "port", None) is not None:
        overrides["port"] = args.port
    if getattr(args, "workers", None) is not None:
        overrides["workers"] = args.workers
    try:
        return Settings(**overrides)
    except ValidationError as exc:
        raise InputError(_validation_line(exc, "settings")) from None


def cmd_serve(args: argparse.Namespace) -> int:
    import logging

    import uvicorn

    from service.app import create_app

    settings = _settings_from(args)
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s %(levelname)s %(message)s")
    if not settings.api_keys and settings.host not in ("127.0.0.1", "localhost", "::1"):
        print(
            f"probebake: warning: serving on {settings.host} with no API keys (set PROBEBAKE_API_KEYS)",
            file=sys.stderr,
        )
    from service.store import DataDirError

    try:
        app = create_app(settings)
    except DataDirError as exc:
        raise InputError(str(exc)) from None
    print(
        f"probebake: serving on http://{settings.host}:{settings.port}/ (data: {settings.data_dir})",
        file=sys.stderr,
        flush=True,
    )
    uvicorn.run(app, host=settings.host, port=settings.port, log_level=args.log_level, timeout_graceful_shutdown=15)
    return 0


def _checked_store(settings):
    """The job database, migrated and checked; a damaged or unreachable one is one line, exit 2."""
    from service.app import open_store
    from service.store import DataDirError

    try:
        return open_store(settings)
    except DataDirError as exc:
        raise InputError(str(exc)) from None


def _worker_check(settings) -> int:
    """`probebake worker --check`: exit 0 when a worker of this host heartbeats (a container healthcheck)."""
    import socket

    from service.store import JobStore

    store = JobStore(settings.job_database_url)
    try:
        host = socket.gethostname()
        alive = [w for w in store.list_workers() if w.hostname == host
                 and store.worker_alive(w, settings.heartbeat_timeout_s)]
    finally:
        store.dispose()
    print(f"{len(alive)} live worker(s) on {host}")
    return 0 if alive else 1


def cmd_worker(args: argparse.Namespace) -> int:
    import logging

    from service.worker import Worker

    settings = _settings_from(args)
    if getattr(args, "check", False):
        return _worker_check(settings)
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s %(levelname)s %(message)s")
    if settings.distributed:  # a Celery worker on PROBEBAKE_BROKER_URL (docs/FARM.md)
        from service.celery_tasks import run_worker

        _checked_store(settings).dispose()
        run_worker(settings)
        return 0
    _checked_store(settings).dispose()
    worker = Worker(settings)
    signal.signal(signal.SIGTERM, lambda *_: worker.stopping.set())
    signal.signal(signal.SIGINT, lambda *_: worker.stopping.set())
    worker.run_forever()
    return 0


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="probebake", description="Bake light probes for glTF scenes.")
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")

    p = sub.add_parser("bake", help="bake probe volumes of a scene into a folder")
    p.add_argument("scene", metavar="SCENE", help=".glb or .gltf file")
    p.add_argument(
        "--volumes",
        required=True,
        metavar="VOLUMES.json|auto",
        help='JSON list of volume specs (or {"volumes": [...]}), or "auto"',
    )
    p.add_argument("--preset", choices=("draft", "default", "high"), default="default")
    p.add_argument("--settings", metavar="SETTINGS.json", help="renderer settings overrides (JSON object)")
    p.add_argument("--camera", action="append", metavar="CAMERA.json", help="a preview camera (repeatable)")
    p.add_argument("--environment", metavar="FILE|r,g,b",
                   help="the sky: an equirectangular .hdr / .exr (CONTRACT.md's mapping) or a constant radiance r,g,b")
    p.add_argument("--out", required=True, metavar="DIR", help="output folder")
    p.set_defaults(func=cmd_bake)

    p = sub.add_parser("relight", help="bake again with other lights / emission, reusing an earlier bake's geometry")
    p.add_argument("dir", metavar="DIR", help="the earlier bake's output folder (holds transport_state.npz)")
    p.add_argument("--scene", required=True, metavar="SCENE", help=".glb or .gltf: the same geometry, relit")
    p.add_argument("--settings", metavar="SETTINGS.json", help="light-only setting overrides (JSON object)")
    p.add_argument("--camera", action="append", metavar="CAMERA.json", help="a preview camera (repeatable)")
    p.add_argument("--out", required=True, metavar="DIR", help="output folder")
    p.set_defaults(func=cmd_relight)

    p = sub.add_parser("sample", help="irradiance at points with normals, from a bake")
    p.add_argument("dir", metavar="DIR", help="a bake output folder")
    p.add_argument("--points", required=True, metavar="POINTS.npy", help="(N, 3) world positions")
    p.add_argument("--normals", required=True, metavar="NORMALS.npy", help="(N, 3) normals")
    p.add_argument("--out", required=True, metavar="E.npy", help="(N, 3) float32 irradiance")
    p.set_defaults(func=cmd_sample)

    p = sub.add_parser("preview", help="render a preview image lit by a bake's probes")
    p.add_argument("dir", metavar="DIR", help="a bake output folder")
    p.add_argument("--camera", required=True, metavar="CAMERA.json")
    p.add_argument("--size", default="512x512", metavar="WxH")
    p.add_argument("--out", metavar="IMAGE.png", help="tonemapped 8-bit sRGB image")
    p.add_argument("--hdr", metavar="IMAGE.exr", help="linear radiance, float32 RGB OpenEXR (with or without --out)")
    p.add_argument("--view", default="lit", metavar="VIEW",
                   help="lit (default) | indirect (albedo x probe irradiance / pi) | irradiance (probes') | "
                        "probes (spheres shaded by their SH) | state (spheres by probe state) | "
                        "weights (per-volume blend weights)")
    p.add_argument("--stats", metavar="STATS.json", help="write render timings here")
    p.set_defaults(func=cmd_preview)

    p = sub.add_parser("export", help="write a bake in a format an engine loads as it is")
    p.add_argument("dir", metavar="DIR", help="a bake output folder")
    p.add_argument("--format", required=True, choices=("threejs", "bevy", "gltf"),
                   help="threejs: LightProbeGrid atlas + loader; bevy: irradiance volume KTX2 (RGB9E5) + "
                        "transforms; gltf: probes.gltf + probes.bin (valid glTF accessors)")
    p.add_argument("--out", metavar="OUT", help="output folder (default DIR/exports/FORMAT)")
    p.set_defaults(func=cmd_export)

    for name, helptext, func in (
        ("serve", "run the HTTP service (and its worker)", cmd_serve),
        ("worker", "run one bake worker (no HTTP): on the data dir's queue, or a Celery worker when "
                   "PROBEBAKE_BROKER_URL is set", cmd_worker),
    ):
        p = sub.add_parser(name, help=helptext)
        if name == "serve":
            p.add_argument("--host", default=None, help="bind address (default 127.0.0.1, PROBEBAKE_HOST)")
            p.add_argument("--port", type=int, default=None, help="port (default 8000, PROBEBAKE_PORT)")
            p.add_argument("--log-level", default="info", choices=("critical", "error", "warning", "info", "debug"))
        p.add_argument(
            "--data",
            default=None,
            metavar="DIR",
            help="scenes, job database and outputs (default ./data, PROBEBAKE_DATA)",
        )
        p.add_argument("--workers", type=int, default=None, help="worker processes (default 1, PROBEBAKE_WORKERS)")
        if name == "worker":
            p.add_argument("--check", action="store_true",
                           help="exit 0 when a worker on this host heartbeats (for container healthchecks)")
        p.set_defaults(func=func)
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        return int(args.func(args) or 0)
    except InputError as exc:
        return _fail(str(exc))
    except (FileNotFoundError, IsADirectoryError, NotADirectoryError, PermissionError) as exc:
        return _fail(f"{exc.strerror or exc}: {exc.filename}" if exc.filename else str(exc))
    except KeyboardInterrupt:
        print("probebake: interrupted", file=sys.stderr)
        return EXIT_INTERRUPTED
    except Exception as exc:
        # the renderer's own bad-input errors (SceneError, VolumeError, EnvironmentImageError: coded)
        if getattr(exc, "code", None) in ("scene_invalid", "volume_invalid", "too_many_probes", "environment_invalid"):
            return _fail(str(exc) or type(exc).__name__)
        if isinstance(exc, ModuleNotFoundError) and (exc.name or "").startswith("renderer"):
            return _fail(f"the renderer is not installed completely ({exc})", status=1)
        raise


def _fail(message: str, status: int = EXIT_BAD_INPUT) -> int:
    line = " ".join(message.split()) or "bad input"
    print(f"probebake: error: {line}", file=sys.stderr)
    return status


if __name__ == "__main__":
    sys.exit(main())
