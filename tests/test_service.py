"""The HTTP service through FastAPI's TestClient: every route, every error code, the cache hit,
cancellation, key isolation, safe uploads and malformed scenes.

Scenes are read by the real loader (renderer.scene); bakes run a fake (tests.test_service_support)
in a worker driven by the test, so that these tests are fast and need no GL. The real renderer
behind a real `probebake serve` process is exercised in tests/test_service_process.py.
"""

from __future__ import annotations

import base64
import io
import json
import os
import struct
import sys
import threading
import time
import types
import zipfile
from pathlib import Path

import numpy as np
import pytest
from fastapi.testclient import TestClient

from service.app import create_app
from service.settings import Settings
from service.store import BakeRecord
from service.worker import Worker
from tests.test_service_support import FAKE_CALLABLE, glb_bytes, room_glb, wait_until

GLB = {"Content-Type": "model/gltf-binary"}
ZIP = {"Content-Type": "application/zip"}
SMALL_VOLUME = {"name": "v", "min": [-0.8, 0.2, -0.8], "max": [0.8, 1.8, 0.8], "resolution": [2, 2, 2]}
CAMERA = {"eye": [0, 1, 0.8], "target": [0, 1, -1]}
WAIT_S = 20.0


def scenes_dir() -> Path:
    root = os.environ.get("PROBEBAKE_SCENES")
    if not root or not Path(root).is_dir():
        pytest.skip("PROBEBAKE_SCENES is not set (or not a folder): the shared real scenes are not available")
    return Path(root)


@pytest.fixture
def make_client(tmp_path):
    """make_client(**settings) -> a started TestClient on a fresh data dir (no worker processes)."""
    clients = []

    def factory(**overrides) -> TestClient:
        values = {"data": tmp_path / f"data{len(clients)}", "workers": 0, "bake_callable": FAKE_CALLABLE,
                  "poll_interval_s": 0.02, "progress_interval_s": 0.0, "heartbeat_interval_s": 0.2}
        values.update(overrides)
        client = TestClient(create_app(Settings(**values)))
        client.__enter__()
        clients.append(client)
        return client

    yield factory
    for c in clients:
        c.__exit__(None, None, None)


@pytest.fixture
def client(make_client) -> TestClient:
    return make_client()


def ctx_of(client: TestClient):
    return client.app.state.ctx


def run_worker_once(client: TestClient) -> bool:
    ctx = ctx_of(client)
    return Worker(ctx.settings, store=ctx.store).run_once()


class LiveWorker:
    """A worker loop on a thread of the test process (it heartbeats, so /healthz sees it)."""

    def __init__(self, client: TestClient):
        ctx = ctx_of(client)
        self.worker = Worker(ctx.settings, store=ctx.store)
        self.thread = threading.Thread(target=self.worker.run_forever, daemon=True)
        self.thread.start()

    def stop(self) -> None:
        self.worker.stopping.set()
        self.thread.join(WAIT_S)


@pytest.fixture
def live_worker(client):
    w = LiveWorker(client)
    wait_until(lambda: client.get("/healthz").status_code == 200, "the worker to register")
    yield w
    w.stop()


def assert_error(response, status: int, code: str | None = None) -> dict:
    assert response.status_code == status, response.text
    body = response.json()
    assert set(body) == {"detail"}, body
    assert isinstance(body["detail"]["code"], str) and body["detail"]["code"]
    assert isinstance(body["detail"]["message"], str) and body["detail"]["message"]
    if code is not None:
        assert body["detail"]["code"] == code, body
    return body["detail"]


def upload(client: TestClient, data: bytes = None, headers=GLB, **kw):
    return client.post("/v1/scenes", content=room_glb() if data is None else data, headers=headers, **kw)


def scene_id(client: TestClient, data: bytes = None, headers=GLB, **kw) -> str:
    r = upload(client, data, headers, **kw)
    assert r.status_code in (200, 201), r.text
    return r.json()["id"]


def bake_request(sid: str, **extra) -> dict:
    return {"scene_id": sid, "volumes": [SMALL_VOLUME], "preset": "draft", **extra}


def wait_status(client: TestClient, bake_id: str, statuses, headers=None) -> dict:
    def done():
        body = client.get(f"/v1/bakes/{bake_id}", headers=headers).json()
        return body if body["status"] in statuses else None
    return wait_until(done, f"bake {bake_id} to reach {statuses}")


def zip_bytes(files: dict[str, bytes], symlinks: dict[str, str] | None = None) -> bytes:
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w", zipfile.ZIP_DEFLATED) as zf:
        for name, data in files.items():
            zf.writestr(name, data)
        for name, target in (symlinks or {}).items():
            info = zipfile.ZipInfo(name)
            info.external_attr = (0o120777 << 16)
            zf.writestr(info, target)
    return buf.getvalue()


def gltf_with_bin() -> tuple[bytes, bytes]:
    """A .gltf (JSON) + its .bin, from the room GLB."""
    glb = room_glb()
    json_len = int.from_bytes(glb[12:16], "little")
    doc = json.loads(glb[20:20 + json_len])
    blob = glb[20 + json_len + 8:]
    doc["buffers"] = [{"byteLength": doc["buffers"][0]["byteLength"], "uri": "room%20data.bin"}]
    return json.dumps(doc).encode(), blob


# ---- service routes ----------------------------------------------------------------------------

def test_page_docs_openapi(client):
    r = client.get("/")
    assert r.status_code == 200 and "text/html" in r.headers["content-type"]
    assert "/static/app.js" in r.text
    assert client.get("/static/app.js").status_code == 200
    assert client.get("/docs").status_code == 200
    schema = client.get("/openapi.json").json()
    for path in ("/v1/scenes", "/v1/scenes/{scene_id}", "/v1/bakes", "/v1/bakes/{bake_id}",
                 "/v1/bakes/{bake_id}/events", "/v1/bakes/{bake_id}/manifest.json", "/v1/bakes/{bake_id}/probes.bin",
                 "/v1/bakes/{bake_id}/probes.npz", "/v1/bakes/{bake_id}/previews/{k}.png",
                 "/v1/bakes/{bake_id}/sample", "/healthz"):
        assert path in schema["paths"], path
    assert "VolumeSpec" in schema["components"]["schemas"]
    assert "BakePublic" in schema["components"]["schemas"]
    route = schema["paths"]["/v1/bakes/{bake_id}/previews/{k}.png"]["get"]
    params = {p["name"]: p["schema"] for p in route["parameters"]}
    assert params["view"]["enum"] == ["lit", "indirect", "irradiance", "probes", "state", "weights"]
    assert params["format"]["enum"] == ["png", "exr"] and params["view"]["default"] == "lit"


def test_unknown_route_and_method_have_the_error_shape(client):
    assert_error(client.get("/v1/nothing"), 404, "not_found")
    assert_error(client.put("/v1/bakes"), 405)


def test_healthz_needs_a_live_worker(client):
    detail = assert_error(client.get("/healthz"), 503, "worker_down")
    assert "worker" in detail["message"]
    w = LiveWorker(client)
    try:
        body = wait_until(lambda: client.get("/healthz").status_code == 200 and client.get("/healthz").json(),
                          "healthz 200")
        assert body["status"] == "ok" and body["workers"][0]["alive"]
    finally:
        w.stop()
    assert_error(client.get("/healthz"), 503, "worker_down")


# ---- scenes ------------------------------------------------------------------------------------------

def test_upload_glb_then_same_content_again(client):
    r = upload(client)
    assert r.status_code == 201, r.text
    body = r.json()
    assert len(body["id"]) == 64 and body["triangles"] == 14
    assert body["bounds"] == [[-1.0, 0.0, -1.0], [1.0, 2.0, 1.0]]
    assert [m["name"] for m in body["materials"]] == ["white", "panel"]
    assert body["materials"][1]["emissive"] == [4.0, 4.0, 4.0]
    assert body["lights"] == [] and body["warnings"] == [] and body["format"] == "glb"
    again = upload(client)
    assert again.status_code == 200 and again.json() == body
    got = client.get(f"/v1/scenes/{body['id']}")
    assert got.status_code == 200 and got.json() == body
    assert (ctx_of(client).data_dir / "scenes" / body["id"] / "scene.glb").is_file()


def test_upload_with_lights(client):
    data = glb_bytes([(room_glb_tris(), {"name": "m"})],
                     lights=[{"type": "point", "intensity": 3.0, "color": [1, 0.5, 0.25], "position": [0, 1.5, 0]}])
    body = upload(client, data).json()
    assert len(body["lights"]) == 1
    light = body["lights"][0]
    assert light["kind"] == "point" and light["intensity"] == 3.0 and light["position"] == [0, 1.5, 0]


def room_glb_tris():
    from tests.scenes import box_triangles
    return box_triangles([-1, 0, -1], [1, 2, 1], inward=True)


def test_unknown_scene_is_404(client):
    assert_error(client.get("/v1/scenes/" + "0" * 64), 404, "scene_not_found")
    assert_error(client.get("/v1/scenes/not-a-hash"), 404)


def test_upload_zip_with_gltf_and_bin(client):
    gltf, blob = gltf_with_bin()
    r = upload(client, zip_bytes({"room/room.gltf": gltf, "room/room data.bin": blob}), ZIP)
    assert r.status_code == 201, r.text
    assert r.json()["triangles"] == 14 and r.json()["format"] == "gltf"


@pytest.mark.parametrize("files,symlinks,status,code", [
    ({"../evil.gltf": b"{}"}, None, 400, "zip_unsafe"),
    ({"/abs/evil.gltf": b"{}"}, None, 400, "zip_unsafe"),
    ({"a.gltf": b"{}"}, {"link.bin": "/etc/passwd"}, 400, "zip_unsafe"),
    ({"a.gltf": b"{}", "b.gltf": b"{}"}, None, 400, "zip_ambiguous"),
    ({"readme.txt": b"hello"}, None, 400, "zip_no_gltf"),
])
def test_unsafe_or_wrong_zips_are_refused(client, files, symlinks, status, code):
    detail = assert_error(upload(client, zip_bytes(files, symlinks), ZIP), status, code)
    assert "zip" in detail["message"]
    assert not list((ctx_of(client).data_dir / "scenes").iterdir())


def test_zip_caps(make_client):
    c = make_client(max_zip_entries=3, max_zip_ratio=50)
    many = zip_bytes({f"f{i}.bin": b"x" for i in range(5)} | {"a.gltf": b"{}"})
    assert_error(upload(c, many, ZIP), 413, "zip_too_many_entries")
    bomb = zip_bytes({"a.gltf": b"{}", "zeros.bin": bytes(8 * 1024 * 1024)})
    detail = assert_error(upload(c, bomb, ZIP), 413, "zip_ratio")
    assert "zeros.bin" in detail["message"]
    c2 = make_client(max_zip_total_bytes=1000)
    assert_error(upload(c2, zip_bytes({"a.gltf": b"{}", "big.bin": os.urandom(5000)}), ZIP), 413, "zip_too_large")


def test_gltf_uris_stay_inside_the_upload(client):
    gltf, blob = gltf_with_bin()
    doc = json.loads(gltf)
    for uri, word in (("../outside.bin", "outside"), ("/etc/passwd", "outside"), ("http://example.com/a.bin", "URL"),
                      ("missing.bin", "missing")):
        doc["buffers"][0]["uri"] = uri
        detail = assert_error(upload(client, zip_bytes({"s.gltf": json.dumps(doc).encode(), "x.bin": blob}), ZIP),
                              422, "scene_invalid")
        assert word in detail["message"], detail
    # a bare .gltf cannot bring its files
    detail = assert_error(upload(client, gltf, {"Content-Type": "model/gltf+json"}), 422, "scene_invalid")
    assert "zip" in detail["message"]


def test_glb_layout_and_data_uri_size_are_checked_at_upload(client):
    """The upload checks are the loader's container code: a chunk length off by one byte and a
    data: URI larger than its buffer's byteLength are refused with 422 (issue 13.5, 13.8)."""
    glb = bytearray(room_glb())
    struct.pack_into("<I", glb, 12, struct.unpack_from("<I", glb, 12)[0] - 1)
    detail = assert_error(upload(client, bytes(glb)), 422, "scene_invalid")
    assert "multiple of 4" in detail["message"], detail
    gltf, blob = gltf_with_bin()
    doc = json.loads(gltf)
    doc["buffers"][0]["uri"] = "data:application/octet-stream;base64," + base64.b64encode(blob + bytes(4)).decode()
    detail = assert_error(upload(client, json.dumps(doc).encode(), {"Content-Type": "model/gltf+json"}), 422,
                          "scene_invalid")
    assert f"buffers[0].uri data decodes to {len(blob) + 4} bytes" in detail["message"], detail
    doc["buffers"][0]["uri"] = "data:application/octet-stream;base64," + base64.b64encode(blob).decode()
    r = upload(client, json.dumps(doc).encode(), {"Content-Type": "model/gltf+json"})
    assert r.status_code in (200, 201) and r.json()["triangles"] == 14, r.text


def test_upload_limits_and_bad_bodies(make_client):
    c = make_client(max_upload_bytes=1000)
    big = room_glb() + bytes(2000)
    detail = assert_error(upload(c, big), 413, "upload_too_large")
    assert "1000" in detail["message"]

    def chunks():  # no Content-Length: the cap is enforced while streaming
        for _ in range(10):
            yield bytes(300)
    assert_error(c.post("/v1/scenes", content=chunks(), headers=GLB), 413, "upload_too_large")
    assert_error(upload(c, b""), 400, "empty_upload")
    assert_error(upload(c, b"\x00\x01 definitely not a scene"), 415, "unsupported_format")
    assert_error(c.post("/v1/scenes", files={"file": ("a.glb", b"glTF")}), 415, "unsupported_media_type")
    detail = assert_error(upload(c, b"glTF\x02\x00\x00\x00"), 422, "scene_invalid")
    assert "truncated" in detail["message"]
    assert_error(upload(c, b'{"asset": '), 422, "scene_invalid")
    assert not list((c.app.state.ctx.data_dir / "tmp").iterdir())


def test_too_many_triangles_is_413(make_client):
    c = make_client(max_triangles=10)
    detail = assert_error(upload(c), 413, "too_many_triangles")
    assert "10" in detail["message"]


def test_empty_scene_is_refused(client):
    points_only = glb_bytes([(room_glb_tris(), {"name": "m"})], mode=0)
    detail = assert_error(upload(client, points_only), 422, "scene_invalid")
    assert "no triangles" in detail["message"] and "POINTS" in detail["message"]


MUST_FAIL = {  # file -> a word the error message must contain
    "BoxWithInfinites.glb": "nan",
    "AllIndicesOutOfRange.gltf": "out of range",
    "IndexOutOfRange.gltf": "out of range",
    "BoxTextured.gltf": "missing",
    "RecursiveNodes.gltf": "cycle",
    "badArray.gltf": "array",
    "badNumber.gltf": "number",
    **{f"Mesh_PrimitiveMode_{i:02d}.gltf": "no triangles" for i in (0, 1, 2, 3, 7, 8, 9, 10)},
}


def malformed_uploads(root: Path):
    """(name, bytes, headers) for every scene file in malformed/: a GLB as is, a .gltf zipped with the
    files of its folder that are not other scenes."""
    for path in sorted(root.rglob("*")):
        if path.suffix.lower() == ".glb":
            yield path.name, path.read_bytes(), GLB
        elif path.suffix.lower() == ".gltf":
            files = {path.name: path.read_bytes()}
            for sibling in path.parent.iterdir():
                if sibling.is_file() and sibling.suffix.lower() not in (".gltf", ".md", ".txt") and sibling != path:
                    files[sibling.name] = sibling.read_bytes()
            yield path.name, zip_bytes(files), ZIP


def test_malformed_scenes_get_4xx_naming_the_problem(client, live_worker):
    root = scenes_dir() / "malformed"
    seen = set()
    for name, data, headers in malformed_uploads(root):
        r = upload(client, data, headers)
        seen.add(name)
        assert r.status_code < 500, f"{name}: {r.status_code} {r.text}"
        if name in MUST_FAIL:
            detail = assert_error(r, r.status_code)
            assert 400 <= r.status_code < 500, f"{name} loaded but must be refused"
            assert MUST_FAIL[name] in detail["message"].lower(), f"{name}: {detail}"
        else:  # a correct load (bad normals are not used; fans and strips are triangles)
            assert r.status_code in (200, 201), f"{name}: {r.text}"
            assert r.json()["triangles"] > 0
        assert client.get("/healthz").status_code == 200, f"unhealthy after {name}"
    assert set(MUST_FAIL) <= seen, set(MUST_FAIL) - seen


# ---- bakes ----------------------------------------------------------------------------------------

def test_bake_lifecycle_outputs_and_cache_hit(client):
    sid = scene_id(client)
    r = client.post("/v1/bakes", json=bake_request(sid, cameras=[CAMERA]))
    assert r.status_code == 202, r.text
    bake = r.json()
    assert bake["status"] == "queued" and bake["progress"] == 0 and bake["cached"] is False
    assert r.headers["location"] == f"/v1/bakes/{bake['id']}"
    for key in ("id", "status", "progress", "stage", "error", "stats", "created_at", "started_at", "finished_at"):
        assert key in bake
    bid = bake["id"]
    assert_error(client.get(f"/v1/bakes/{bid}/probes.npz"), 409, "not_ready")

    # the same request while it is queued is the same bake
    same = client.post("/v1/bakes", json=bake_request(sid, cameras=[CAMERA]))
    assert same.status_code == 202 and same.json()["id"] == bid

    assert run_worker_once(client)
    done = client.get(f"/v1/bakes/{bid}").json()
    assert done["status"] == "succeeded" and done["progress"] == 1.0 and done["error"] is None
    probes = int(np.prod(SMALL_VOLUME["resolution"]))   # the request's volume reached the bake
    assert sum(done["stats"]["probe_states"].values()) == probes
    assert done["started_at"] and done["finished_at"] and done["attempts"] == 1

    manifest = client.get(f"/v1/bakes/{bid}/manifest.json")
    assert manifest.status_code == 200 and manifest.json()["preset"] == "draft"
    assert client.get(f"/v1/bakes/{bid}/probes.bin").content
    npz = np.load(io.BytesIO(client.get(f"/v1/bakes/{bid}/probes.npz").content))
    assert npz["v0_sh"].shape == (probes, 9, 3)
    png = client.get(f"/v1/bakes/{bid}/previews/0.png")
    assert png.status_code == 200 and png.headers["content-type"] == "image/png"
    assert png.content.startswith(b"\x89PNG")
    assert_error(client.get(f"/v1/bakes/{bid}/previews/1.png"), 404, "output_missing")
    assert_error(client.get(f"/v1/bakes/{bid}/previews/x.png"), 422)
    probes = client.get(f"/v1/bakes/{bid}/previews/0.png", params={"view": "probes"})
    assert probes.status_code == 200 and probes.content.startswith(b"\x89PNG")
    exr = client.get(f"/v1/bakes/{bid}/previews/0.png", params={"format": "exr"})
    assert exr.status_code == 200 and exr.headers["content-type"] == "image/x-exr"
    assert exr.content.startswith(b"v/1\x01")
    assert_error(client.get(f"/v1/bakes/{bid}/previews/0.png", params={"view": "probes", "format": "exr"}), 404,
                 "output_missing")
    for query, code, word in (({"view": "sideways"}, "bad_view", "'sideways'"),
                              ({"format": "tiff"}, "bad_format", "'tiff'")):
        bad = client.get(f"/v1/bakes/{bid}/previews/0.png", params=query)
        assert_error(bad, 422, code)
        assert word in bad.json()["detail"]["message"]
    assert client.get(f"/v1/bakes/{bid}/stats.json").json() == done["stats"]   # the record holds the bake's stats
    assert not list((ctx_of(client).data_dir / "bakes" / ".tmp").iterdir())

    t0 = time.perf_counter()
    hit = client.post("/v1/bakes", json=bake_request(sid, cameras=[CAMERA]))
    hit_s = time.perf_counter() - t0
    assert hit.status_code == 200 and hit.json()["cached"] is True and hit.json()["id"] == bid
    assert hit.json()["status"] == "succeeded"
    print(f"cache hit answered in {hit_s * 1000:.1f} ms (TestClient)")
    assert not run_worker_once(client), "a cache hit must queue no work"

    # a different request is a different bake
    other = client.post("/v1/bakes", json=bake_request(sid, preset="default"))
    assert other.status_code == 202 and other.json()["id"] != bid


def test_equivalent_requests_share_the_cache(client):
    """Explicit default settings = no settings; an AABB = the same oriented box."""
    sid = scene_id(client)
    bid = client.post("/v1/bakes", json=bake_request(sid)).json()["id"]
    run_worker_once(client)
    obb = {"name": "v", "center": [0, 1, 0], "half_extents": [0.8, 0.8, 0.8], "resolution": [2, 2, 2]}
    hit = client.post("/v1/bakes", json={"scene_id": sid, "volumes": [obb], "preset": "draft",
                                         "settings": {"cube_resolution": 16}})
    assert hit.status_code == 200 and hit.json()["id"] == bid


def test_bake_unknown_scene_is_404(client):
    assert_error(client.post("/v1/bakes", json=bake_request("a" * 64)), 404, "scene_not_found")
    assert_error(client.get("/v1/bakes/nope"), 404, "not_found")
    assert_error(client.get("/v1/bakes/" + "b" * 32 + "/events"), 404)
    assert_error(client.delete("/v1/bakes/" + "b" * 32), 404)


@pytest.mark.parametrize("volume,words", [
    ({"min": [0, 0, 0], "max": [1, 1, 1], "resolution": [1, 2, 2]}, "resolution must be >= 2"),
    ({"min": [1, 0, 0], "max": [0, 1, 1], "resolution": [2, 2, 2]}, "min must be < max"),
    ({"center": [0, 0, 0], "half_extents": [1, 0, 1], "spacing": 0.5}, "half_extents must be > 0"),
    ({"min": [0, 0, 0], "max": [1, 1, 1], "spacing": 0}, "spacing must be > 0"),
    ({"min": [0, 0, 0], "max": [1, 1, 1], "resolution": [2, 2, 2], "spacing": 1}, "not both"),
    ({"min": [0, 0, 0], "max": [1, 1, 1]}, "resolution"),
    ({"min": [0, 0, 0], "resolution": [2, 2, 2]}, "both min and max"),
    ({"center": [0, 0, 0], "half_extents": [1, 1, 1], "rotation": [0, 0, 0, 2], "resolution": [2, 2, 2]},
     "unit quaternion"),
    ({"min": [0, 0, 0], "max": [1, 1, 1], "resolution": [2, 2, 2], "colour": "red"}, "colour"),
    ({"min": [0, 0], "max": [1, 1, 1], "resolution": [2, 2, 2]}, "min"),
])
def test_bad_volume_specs_are_422(client, volume, words):
    sid = scene_id(client)
    detail = assert_error(client.post("/v1/bakes", json={"scene_id": sid, "volumes": [volume]}), 422,
                          "validation_error")
    assert words in detail["message"], detail


def test_non_finite_numbers_are_422(client):
    sid = scene_id(client)
    volume = {"min": [0, 0, "NAN"], "max": [1, 1, 1], "resolution": [2, 2, 2]}
    raw = json.dumps({"scene_id": sid, "volumes": [volume]}).replace('"NAN"', "NaN")
    detail = assert_error(client.post("/v1/bakes", content=raw, headers={"Content-Type": "application/json"}),
                          422, "validation_error")
    assert "volumes[0].min" in detail["message"]
    raw = json.dumps({"scene_id": sid, "settings": {"bounce_tolerance": "INF"}}).replace('"INF"', "Infinity")
    assert_error(client.post("/v1/bakes", content=raw, headers={"Content-Type": "application/json"}), 422)


def test_other_bad_bake_requests(make_client):
    c = make_client(max_probes_per_bake=100, max_cameras=1)
    sid = scene_id(c)
    assert_error(c.post("/v1/bakes", json=bake_request(sid, preset="ultra")), 422, "validation_error")
    assert_error(c.post("/v1/bakes", json={"scene_id": sid, "volumes": "everything"}), 422, "validation_error")
    assert_error(c.post("/v1/bakes", json={"scene_id": sid, "volumes": []}), 422, "validation_error")
    detail = assert_error(c.post("/v1/bakes", json=bake_request(sid, settings={"warp_speed": 9})), 422,
                          "settings_invalid")
    assert "warp_speed" in detail["message"]
    assert_error(c.post("/v1/bakes", json=bake_request(sid, settings={"cube_resolution": 100000})), 422,
                 "settings_invalid")
    big = {"min": [-1, 0, -1], "max": [1, 2, 1], "resolution": [10, 10, 10]}
    detail = assert_error(c.post("/v1/bakes", json={"scene_id": sid, "volumes": [big]}), 422, "too_many_probes")
    assert "100" in detail["message"]
    dense = {"min": [-1, 0, -1], "max": [1, 2, 1], "spacing": 0.01}
    assert_error(c.post("/v1/bakes", json={"scene_id": sid, "volumes": [dense]}), 422, "too_many_probes")
    assert_error(c.post("/v1/bakes", json=bake_request(sid, cameras=[CAMERA, CAMERA])), 422, "too_many_cameras")
    bad_cam = {"eye": [0, 1, 0], "target": [0, 1, 0]}
    assert_error(c.post("/v1/bakes", json=bake_request(sid, cameras=[bad_cam])), 422, "validation_error")
    assert_error(c.post("/v1/bakes", content=b"{not json", headers={"Content-Type": "application/json"}), 422)
    assert_error(c.post("/v1/bakes", json={"volumes": "auto"}), 422, "validation_error")


def test_json_body_cap(make_client):
    c = make_client(max_json_bytes=200)
    assert_error(c.post("/v1/bakes", content=b"{" + b" " * 500 + b"}", headers={"Content-Type": "application/json"}),
                 413, "body_too_large")


def test_auto_volume_bake(client):
    sid = scene_id(client)
    r = client.post("/v1/bakes", json={"scene_id": sid, "volumes": "auto", "preset": "draft"})
    assert r.status_code == 202 and r.json()["volumes"] == "auto"
    run_worker_once(client)
    assert client.get(f"/v1/bakes/{r.json()['id']}").json()["status"] == "succeeded"


def test_failed_bakes_report_their_error(client):
    sid = scene_id(client)
    fail = client.post("/v1/bakes", json={"scene_id": sid, "volumes": [{**SMALL_VOLUME, "name": "fail"}]}).json()
    run_worker_once(client)
    body = client.get(f"/v1/bakes/{fail['id']}").json()
    assert body["status"] == "failed" and body["error"]["code"] == "bake_invalid"
    assert "refuses" in body["error"]["message"] and body["stats"] is None
    boom = client.post("/v1/bakes", json={"scene_id": sid, "volumes": [{**SMALL_VOLUME, "name": "explode"}]}).json()
    run_worker_once(client)
    body = client.get(f"/v1/bakes/{boom['id']}").json()
    assert body["status"] == "failed" and body["error"]["code"] == "bake_error"
    assert "exploded" in body["error"]["message"]
    assert_error(client.get(f"/v1/bakes/{boom['id']}/manifest.json"), 409, "not_ready")
    assert_error(client.delete(f"/v1/bakes/{boom['id']}"), 409, "already_finished")
    # a failed bake is not a cache entry: asking again queues it again
    again = client.post("/v1/bakes", json={"scene_id": sid, "volumes": [{**SMALL_VOLUME, "name": "explode"}]})
    assert again.status_code == 202 and again.json()["id"] != boom["id"]


def test_renderer_missing_fails_the_bake_clearly(make_client):
    c = make_client(bake_callable="renderer.no_such_module:bake_scene")
    bid = c.post("/v1/bakes", json=bake_request(scene_id(c))).json()["id"]
    run_worker_once(c)
    body = c.get(f"/v1/bakes/{bid}").json()
    assert body["status"] == "failed" and body["error"]["code"] == "renderer_unavailable"


# ---- events --------------------------------------------------------------------------------------------

def read_events(text: str) -> list[tuple[str, dict]]:
    events = []
    for block in text.split("\n\n"):
        name, data = "message", ""
        for line in block.splitlines():
            if line.startswith("event:"):
                name = line[6:].strip()
            elif line.startswith("data:"):
                data += line[5:].strip()
        if data:
            events.append((name, json.loads(data)))
    return events


def test_events_follow_a_running_bake_to_the_end(client, live_worker, monkeypatch):
    monkeypatch.setenv("PROBEBAKE_FAKE_STEPS", "10")
    monkeypatch.setenv("PROBEBAKE_FAKE_STEP_S", "0.05")
    bid = client.post("/v1/bakes", json=bake_request(scene_id(client))).json()["id"]
    with client.stream("GET", f"/v1/bakes/{bid}/events") as stream:
        assert stream.status_code == 200
        assert stream.headers["content-type"].startswith("text/event-stream")
        text = stream.read().decode()
    events = read_events(text)
    names = [n for n, _ in events]
    assert names[-1] == "end" and names.count("end") == 1 and set(names[:-1]) == {"progress"}
    progress = [d["progress"] for n, d in events if n == "progress"]
    assert len(progress) >= 3, events
    assert progress == sorted(progress)
    assert any(d["status"] == "running" for n, d in events if n == "progress")
    assert any((d["stage"] or "").startswith("batch") for n, d in events if n == "progress")
    final = events[-1][1]
    assert final["status"] == "succeeded" and final["id"] == bid and final["progress"] == 1.0


def test_events_of_a_finished_bake_end_at_once(client):
    bid = client.post("/v1/bakes", json=bake_request(scene_id(client))).json()["id"]
    run_worker_once(client)
    with client.stream("GET", f"/v1/bakes/{bid}/events") as stream:
        events = read_events(stream.read().decode())
    assert [n for n, _ in events] == ["progress", "end"]
    assert events[-1][1]["status"] == "succeeded"


# ---- cancel ---------------------------------------------------------------------------------------------

def test_cancel_a_queued_bake(client):
    bid = client.post("/v1/bakes", json=bake_request(scene_id(client))).json()["id"]
    r = client.delete(f"/v1/bakes/{bid}")
    assert r.status_code == 200 and r.json()["status"] == "canceled"
    assert r.json()["error"]["code"] == "canceled" and r.json()["finished_at"]
    assert client.delete(f"/v1/bakes/{bid}").status_code == 200  # idempotent
    assert not run_worker_once(client), "a canceled bake must not run"
    assert_error(client.get(f"/v1/bakes/{bid}/probes.npz"), 409, "not_ready")


def test_cancel_a_running_bake_between_batches(client, live_worker, monkeypatch):
    monkeypatch.setenv("PROBEBAKE_FAKE_STEPS", "400")
    monkeypatch.setenv("PROBEBAKE_FAKE_STEP_S", "0.05")
    bid = client.post("/v1/bakes", json=bake_request(scene_id(client))).json()["id"]
    wait_status(client, bid, {"running"})
    wait_until(lambda: client.get(f"/v1/bakes/{bid}").json()["progress"] > 0, "some progress")
    r = client.delete(f"/v1/bakes/{bid}")
    assert r.status_code == 202 and r.json()["cancel_requested"] is True
    body = wait_status(client, bid, {"canceled", "succeeded", "failed"})
    assert body["status"] == "canceled" and body["progress"] < 1
    assert not (ctx_of(client).data_dir / "bakes" / bid).exists()
    assert not list((ctx_of(client).data_dir / "bakes" / ".tmp").iterdir())
    # the worker is free again
    monkeypatch.setenv("PROBEBAKE_FAKE_STEPS", "2")
    monkeypatch.setenv("PROBEBAKE_FAKE_STEP_S", "0")
    nxt = client.post("/v1/bakes", json=bake_request(scene_id(client), preset="default")).json()["id"]
    assert wait_status(client, nxt, {"succeeded", "failed"})["status"] == "succeeded"


def test_cancel_a_finished_bake_is_409(client):
    bid = client.post("/v1/bakes", json=bake_request(scene_id(client))).json()["id"]
    run_worker_once(client)
    assert_error(client.delete(f"/v1/bakes/{bid}"), 409, "already_finished")


# ---- queue -------------------------------------------------------------------------------------------------

def test_queue_full_is_429_with_retry_after(make_client):
    c = make_client(max_queued_bakes=2)
    sid = scene_id(c)
    for preset in ("draft", "default"):
        assert c.post("/v1/bakes", json=bake_request(sid, preset=preset)).status_code == 202
    r = c.post("/v1/bakes", json=bake_request(sid, preset="high"))
    assert_error(r, 429, "queue_full")
    assert int(r.headers["retry-after"]) >= 1
    # a cache hit needs no queue slot; a freed slot takes a bake again
    run_worker_once(c)
    assert c.post("/v1/bakes", json=bake_request(sid, preset="draft")).status_code == 200
    assert c.post("/v1/bakes", json=bake_request(sid, preset="high")).status_code == 202


# ---- dead workers ------------------------------------------------------------------------------------------

def _running_record(store, bake_id: str, attempts: int, worker_id: str, heartbeat_age: float, sid: str):
    now = time.time()
    store.add_bake(BakeRecord(id=bake_id, owner="", scene_id=sid, cache_key=bake_id, request={
        "volumes": [SMALL_VOLUME], "preset": "draft", "settings": {}, "cameras": []}, status="running",
        progress=0.5, stage="capture", output_id=bake_id, attempts=attempts, worker_id=worker_id,
        claim_token="t" + bake_id[:8], heartbeat_at=now - heartbeat_age, created_at=now, started_at=now,
        updated_at=now))


def test_bakes_of_dead_workers_are_requeued_then_failed(client):
    ctx = ctx_of(client)
    sid = scene_id(client)
    store = ctx.store
    # a worker that registered from this process, then "died" (its heartbeat is stale)
    store.register_worker("ghost")
    _running_record(store, "a" * 32, attempts=1, worker_id="ghost", heartbeat_age=999, sid=sid)
    _running_record(store, "b" * 32, attempts=3, worker_id="ghost", heartbeat_age=999, sid=sid)
    # an unknown worker with a fresh heartbeat on the bake: still dead (no such worker)
    _running_record(store, "c" * 32, attempts=1, worker_id="never-registered", heartbeat_age=0, sid=sid)
    assert store.requeue_orphans(timeout_s=5, max_attempts=3) == 3
    a = client.get("/v1/bakes/" + "a" * 32).json()
    b = client.get("/v1/bakes/" + "b" * 32).json()
    c = client.get("/v1/bakes/" + "c" * 32).json()
    assert a["status"] == "queued" and a["progress"] == 0 and c["status"] == "queued"
    assert b["status"] == "failed" and b["error"]["code"] == "worker_lost" and "3 times" in b["error"]["message"]
    # the requeued bake runs to the end on a live worker
    assert run_worker_once(client) and run_worker_once(client)
    assert client.get("/v1/bakes/" + "a" * 32).json()["status"] == "succeeded"
    assert client.get("/v1/bakes/" + "a" * 32).json()["attempts"] == 2


def test_a_worker_that_lost_its_claim_does_not_overwrite(client):
    ctx = ctx_of(client)
    bid = client.post("/v1/bakes", json=bake_request(scene_id(client))).json()["id"]
    claim = ctx.store.claim_next("w1")
    assert claim is not None and claim.bake_id == bid
    ctx.store.requeue_orphans(timeout_s=0.0, max_attempts=5)  # w1 presumed dead
    assert not ctx.store.report_progress(claim, 0.9, "late")
    assert not ctx.store.finish(claim, "succeeded", stats={})
    assert client.get(f"/v1/bakes/{bid}").json()["status"] == "queued"


# ---- sampling ----------------------------------------------------------------------------------------------

@pytest.fixture
def fake_sampling(monkeypatch):
    calls = []

    def sample_irradiance(bake_dir, points, normals, use_gpu=True):
        assert use_gpu is False, "requests must not touch GL"
        calls.append((Path(bake_dir), points.shape, normals.shape))
        assert np.allclose(np.linalg.norm(normals, axis=1), 1)
        return np.tile([[1.0, 2.0, 3.0]], (len(points), 1))

    module = types.ModuleType("renderer.sampling")
    module.sample_irradiance = sample_irradiance
    monkeypatch.setitem(sys.modules, "renderer.sampling", module)
    return calls


def test_sample(make_client, fake_sampling):
    c = make_client(max_sample_points=3)
    bid = c.post("/v1/bakes", json=bake_request(scene_id(c))).json()["id"]
    body = {"points": [[0, 1, 0], [0.5, 1, 0]], "normals": [[0, 2, 0], [1, 0, 0]]}
    assert_error(c.post(f"/v1/bakes/{bid}/sample", json=body), 409, "not_ready")
    run_worker_once(c)
    r = c.post(f"/v1/bakes/{bid}/sample", json=body)
    assert r.status_code == 200, r.text
    assert r.json() == {"irradiance": [[1.0, 2.0, 3.0], [1.0, 2.0, 3.0]]}
    assert fake_sampling[0][0] == ctx_of(c).data_dir / "bakes" / bid
    assert c.post(f"/v1/bakes/{bid}/sample", json={"points": [], "normals": []}).json() == {"irradiance": []}
    assert_error(c.post(f"/v1/bakes/{bid}/sample", json={"points": [[0, 0, 0]], "normals": []}), 422)
    assert_error(c.post(f"/v1/bakes/{bid}/sample", json={"points": [[0, 0, 0]], "normals": [[0, 0, 0]]}), 422)
    assert_error(c.post(f"/v1/bakes/{bid}/sample", json={"points": [[0, 0]], "normals": [[0, 1, 0]]}), 422)
    four = {"points": [[0, 0, 0]] * 4, "normals": [[0, 1, 0]] * 4}
    assert_error(c.post(f"/v1/bakes/{bid}/sample", json=four), 413, "too_many_points")
    assert_error(c.post("/v1/bakes/" + "f" * 32 + "/sample", json=body), 404)


# ---- keys ---------------------------------------------------------------------------------------------------

def test_api_keys_isolate_owners(make_client):
    c = make_client(api_keys=["key-a", "key-b"])
    a = {"Authorization": "Bearer key-a"}
    b = {"Authorization": "Bearer key-b"}
    assert_error(upload(c), 401, "unauthorized")
    r = upload(c, headers={**GLB, "Authorization": "Bearer wrong"})
    assert_error(r, 401, "unauthorized")
    assert r.headers["www-authenticate"] == "Bearer"
    assert_error(c.get("/v1/bakes/x", headers={"Authorization": "Basic a2V5LWE="}), 401)
    health = c.get("/healthz")   # not behind keys: no worker runs here (workers=0), so 503 worker_down, not 401
    assert health.status_code == 503 and health.json()["detail"]["code"] == "worker_down", health.text

    sid = scene_id(c, headers={**GLB, **a})
    assert c.get(f"/v1/scenes/{sid}", headers=a).status_code == 200
    assert_error(c.get(f"/v1/scenes/{sid}", headers=b), 404)
    assert_error(c.post("/v1/bakes", json=bake_request(sid), headers=b), 404, "scene_not_found")

    bid = c.post("/v1/bakes", json=bake_request(sid), headers=a).json()["id"]
    for path in ("", "/events", "/manifest.json", "/probes.npz", "/probes.bin", "/previews/0.png"):
        assert_error(c.get(f"/v1/bakes/{bid}{path}", headers=b), 404)
    assert_error(c.delete(f"/v1/bakes/{bid}", headers=b), 404)
    assert_error(c.post(f"/v1/bakes/{bid}/sample", json={"points": [], "normals": []}, headers=b), 404)
    run_worker_once(c)

    # b uploads the same bytes: b's own copy (201 for b). The cache is per key: a's identical bake is
    # no hit for b (that would tell b what a baked); b's bake is queued and baked under b's id
    r = upload(c, headers={**GLB, **b})
    assert r.status_code == 201 and r.json()["id"] == sid
    assert upload(c, headers={**GLB, **b}).status_code == 200
    mine = c.post("/v1/bakes", json=bake_request(sid), headers=b)
    assert mine.status_code == 202 and mine.json()["cached"] is False and mine.json()["id"] != bid
    hid = mine.json()["id"]
    run_worker_once(c)
    assert c.get(f"/v1/bakes/{hid}/probes.npz", headers=b).status_code == 200
    assert_error(c.get(f"/v1/bakes/{hid}", headers=a), 404)
    assert c.get(f"/v1/bakes/{bid}", headers=a).json()["status"] == "succeeded"
    # b's second ask is a hit of b's own bake
    hit = c.post("/v1/bakes", json=bake_request(sid), headers=b)
    assert hit.status_code == 200 and hit.json()["id"] == hid and hit.json()["cached"] is True


def test_healthz_shows_no_bake_ids_or_counts_without_a_key(make_client):
    c = make_client(api_keys=["key-a"])
    a = {"Authorization": "Bearer key-a"}
    sid = scene_id(c, headers={**GLB, **a})
    bid = c.post("/v1/bakes", json=bake_request(sid), headers=a).json()["id"]
    w = LiveWorker(c)
    try:
        wait_until(lambda: c.get("/healthz", headers=a).status_code == 200, "the worker")
        with_key = c.get("/healthz", headers=a).json()
        assert with_key["queued"] is not None and with_key["running"] is not None
        anonymous = c.get("/healthz")
        assert anonymous.status_code == 200
        body = anonymous.json()
        assert body["queued"] is None and body["running"] is None
        assert all(worker["job"] is None for worker in body["workers"])
        assert bid not in anonymous.text
    finally:
        w.stop()


def test_per_owner_queue_limit(make_client):
    c = make_client(api_keys=["key-a", "key-b"], max_queued_per_owner=2)
    a = {"Authorization": "Bearer key-a"}
    b = {"Authorization": "Bearer key-b"}
    sid = scene_id(c, headers={**GLB, **a})
    scene_id(c, headers={**GLB, **b})
    for preset in ("draft", "default"):
        assert c.post("/v1/bakes", json=bake_request(sid, preset=preset), headers=a).status_code == 202
    r = c.post("/v1/bakes", json=bake_request(sid, preset="high"), headers=a)
    assert_error(r, 429, "queue_full")
    assert "per API key" in r.json()["detail"]["message"] and int(r.headers["retry-after"]) >= 1
    # another key still has room
    assert c.post("/v1/bakes", json=bake_request(sid, preset="high"), headers=b).status_code == 202


def test_zip_with_a_file_where_a_folder_must_go(client):
    detail = assert_error(upload(client, zip_bytes({"a": b"x", "a/b.gltf": b"{}"}), ZIP), 400, "zip_invalid")
    assert "a/b.gltf" in detail["message"]


def test_concurrent_identical_uploads(client):
    data = room_glb(tag=0.01)
    results = []

    def go():
        try:
            results.append(upload(client, data).status_code)
        except Exception as exc:  # noqa: BLE001 - an exception in a thread must fail the test
            results.append(repr(exc))

    threads = [threading.Thread(target=go) for _ in range(4)]
    for t in threads:
        t.start()
    for t in threads:
        t.join(WAIT_S)
    assert len(results) == 4 and all(code in (200, 201) for code in results), results
    sid = client.get("/v1/scenes/" + upload(client, data).json()["id"]).json()["id"]
    assert (ctx_of(client).data_dir / "scenes" / sid / "scene.glb").is_file()


def test_deeply_nested_json_is_4xx_not_500(client):
    """Regression: a RecursionError in the glTF JSON parser was a 500."""
    deep = b'{"asset":' + b"[" * 100_000 + b"]" * 100_000 + b"}"
    detail = assert_error(upload(client, deep, {"Content-Type": "model/gltf+json"}), 422, "scene_invalid")
    assert "nested too deeply" in detail["message"]
    raw = deep + b" " * (-len(deep) % 4)
    glb = b"glTF" + (2).to_bytes(4, "little") + (20 + len(raw)).to_bytes(4, "little") + \
        len(raw).to_bytes(4, "little") + b"JSON" + raw
    assert_error(upload(client, glb), 422, "scene_invalid")
    body = b"[" * 100_000 + b"]" * 100_000
    assert_error(client.post("/v1/bakes", content=body, headers={"Content-Type": "application/json"}), 400)


def test_favicon_is_no_content_not_404(client):
    assert client.get("/favicon.ico").status_code == 204
