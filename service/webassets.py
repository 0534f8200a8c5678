"""The web page's third-party assets: pinned npm packages (package.json / package-lock.json, `npm ci`)
copied into service/static/vendor/ at install time (`make setup` runs `python -m service.webassets`).
Nothing is fetched from the internet at run time; the page and /docs, /redoc load these files.

| package (npm) | files | used by |
|---|---|---|
| three | build/three.module.js, three.core.js; examples/jsm controls/, utils/, | the viewer |
|  | loaders/GLTFLoader.js, lighting/LightProbeGridWebGL.js + Utils |  |
| swagger-ui-dist | swagger-ui-bundle.js, swagger-ui.css, favicon-32x32.png | /docs |
| redoc | bundles/redoc.standalone.js | /redoc |

plus renderer/exports/LightProbeGridLoader.js (the threejs export's loader) as vendor/probebake/.
ReDoc's bundle hard-codes one image on its CDN (the "API docs by Redocly" logo): the copy points it
at a local SVG instead (PATCHES), so that /redoc makes no request outside the service.
"""

from __future__ import annotations

import json
import shutil
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
STATIC_DIR = Path(__file__).parent / "static"
VENDOR_DIR = STATIC_DIR / "vendor"
VENDOR_URL = "/static/vendor"

# (npm package, path inside it, destination under vendor/)
ASSETS = [
    ("three", "build/three.module.js", "three/build/three.module.js"),
    ("three", "build/three.core.js", "three/build/three.core.js"),
    ("three", "LICENSE", "three/LICENSE"),
    ("three", "examples/jsm/controls", "three/addons/controls"),
    ("three", "examples/jsm/utils", "three/addons/utils"),
    ("three", "examples/jsm/loaders/GLTFLoader.js", "three/addons/loaders/GLTFLoader.js"),
    ("three", "examples/jsm/lighting/LightProbeGridWebGL.js", "three/addons/lighting/LightProbeGridWebGL.js"),
    ("three", "examples/jsm/lighting/LightProbeGridUtils.js", "three/addons/lighting/LightProbeGridUtils.js"),
    ("swagger-ui-dist", "swagger-ui-bundle.js", "swagger-ui/swagger-ui-bundle.js"),
    ("swagger-ui-dist", "swagger-ui.css", "swagger-ui/swagger-ui.css"),
    ("swagger-ui-dist", "favicon-32x32.png", "swagger-ui/favicon-32x32.png"),
    ("swagger-ui-dist", "LICENSE", "swagger-ui/LICENSE"),
    ("redoc", "bundles/redoc.standalone.js", "redoc/redoc.standalone.js"),
    ("redoc", "LICENSE", "redoc/LICENSE"),
]
LOADER = ROOT / "renderer" / "exports" / "LightProbeGridLoader.js"
# (destination, text in the package's file, replacement): CDN URLs inside bundles made local
PATCHES = [
    ("redoc/redoc.standalone.js", "https://cdn.redoc.ly/redoc/logo-mini.svg", f"{VENDOR_URL}/redoc/logo-mini.svg"),
]
LOGO_SVG = ('<svg xmlns="http://www.w3.org/2000/svg" width="16" height="16" viewBox="0 0 16 16">'
            '<circle cx="8" cy="8" r="6" fill="#8a94a0"/></svg>\n')


def vendored(path: str) -> bool:
    return (VENDOR_DIR / path).is_file()


def vendor(node_modules: Path = ROOT / "node_modules", dest: Path = VENDOR_DIR) -> dict[str, str]:
    """Copy ASSETS from node_modules into dest; returns {package: version}. FileNotFoundError
    names what is missing (run `npm ci` first)."""
    versions: dict[str, str] = {}
    missing = [f"{pkg}/{src}" for pkg, src, _ in ASSETS if not (node_modules / pkg / src).exists()]
    if missing:
        raise FileNotFoundError(f"not in {node_modules}: {', '.join(missing)} (run `npm ci`)")
    if dest.exists():
        shutil.rmtree(dest)
    for pkg, src, dst in ASSETS:
        source, target = node_modules / pkg / src, dest / dst
        target.parent.mkdir(parents=True, exist_ok=True)
        if source.is_dir():
            shutil.copytree(source, target)
        else:
            shutil.copyfile(source, target)
        versions[pkg] = json.loads((node_modules / pkg / "package.json").read_text())["version"]
    for dst, old, new in PATCHES:
        target = dest / dst
        text = target.read_text(encoding="utf-8")
        if old not in text:
            raise FileNotFoundError(f"{dst}: {old} not found (the package changed: review PATCHES)")
        target.write_text(text.replace(old, new), encoding="utf-8")
    (dest / "redoc" / "logo-mini.svg").write_text(LOGO_SVG)
    (dest / "probebake").mkdir(parents=True, exist_ok=True)
    shutil.copyfile(LOADER, dest / "probebake" / "LightProbeGridLoader.js")
    (dest / "VERSIONS.json").write_text(json.dumps(versions, indent=2, sort_keys=True))
    return versions


def main() -> int:
    try:
        versions = vendor()
    except FileNotFoundError as exc:
        print(f"webassets: {exc}", file=sys.stderr)
        return 1
    print("vendored into service/static/vendor: " + ", ".join(f"{k} {v}" for k, v in sorted(versions.items())))
    return 0


if __name__ == "__main__":
    sys.exit(main())
