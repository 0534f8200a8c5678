"""The routes the viewer page uses (service/routes_viewer.py): scene and bake lists (owner-scoped,
paginated, newest first), stored scene files, engine exports over HTTP, /docs and /redoc from
local assets."""

from __future__ import annotations

import io
import json
import re
import zipfile

import pytest

from service.webassets import vendored
from tests import test_service
from tests.test_service import (
    GLB,
    SMALL_VOLUME,
    assert_error,
    bake_request,
    ctx_of,
    run_worker_once,
    scene_id,
)
from tests.test_service_support import glb_bytes, room_glb

make_client = test_service.make_client  # the same fixture

REAL_RENDERER = "renderer.bake:bake_scene"


def _other_glb() -> bytes:
    import numpy as np

    tri = np.array([[[0, 0, 0], [1, 0, 0], [0, 0, 1]]], np.float32)
    return glb_bytes([(tri, {"pbrMetallicRoughness": {"baseColorFactor": [1, 1, 1, 1]}})])


def test_lists_are_owner_scoped_paginated_newest_first(make_client):
    c = make_client(api_keys=["key-a", "key-b"])
    a, b = {"Authorization": "Bearer key-a"}, {"Authorization": "Bearer key-b"}
    s1 = scene_id(c, headers={**GLB, **a})
    s2 = scene_id(c, _other_glb(), headers={**GLB, **a})
    ids = []
    for k in range(3):
        r = c.post("/v1/bakes", json=bake_request(s1, settings={"seed": k}), headers=a)
        assert r.status_code == 202, r.text
        ids.append(r.json()["id"])
    page = c.get("/v1/scenes", headers=a).json()
    assert [s["id"] for s in page["items"]] == [s2, s1] and page["total"] == 2 and page["next"] is None
    assert page["items"][0]["entry"] and page["items"][0]["triangles"] >= 1
    assert c.get("/v1/scenes", headers=b).json() == {"items": [], "total": 0, "limit": 20, "offset": 0, "next": None}

    first = c.get("/v1/bakes?limit=2", headers=a).json()
    assert [x["id"] for x in first["items"]] == ids[::-1][:2] and first["total"] == 3
    assert first["next"] == "/v1/bakes?limit=2&offset=2"
    second = c.get(first["next"], headers=a).json()
    assert [x["id"] for x in second["items"]] == [ids[0]] and second["next"] is None
    assert c.get("/v1/bakes", headers=b).json()["total"] == 0
    assert c.get(f"/v1/bakes?scene_id={s2}", headers=a).json()["total"] == 0
    assert c.get("/v1/bakes?status=queued", headers=a).json()["total"] == 3
    assert_error(c.get("/v1/bakes"), 401, "unauthorized")
    assert_error(c.get("/v1/bakes?limit=0", headers=a), 422)
    assert_error(c.get("/v1/bakes?limit=101", headers=a), 422)
    assert_error(c.get("/v1/bakes?status=done", headers=a), 422)
    assert_error(c.get("/v1/scenes?offset=-1", headers=a), 422)


def test_scene_files_serve_what_was_uploaded(make_client):
    c = make_client(api_keys=["key-a", "key-b"])
    a, b = {"Authorization": "Bearer key-a"}, {"Authorization": "Bearer key-b"}
    sid = scene_id(c, headers={**GLB, **a})
    entry = c.get("/v1/scenes", headers=a).json()["items"][0]["entry"]
    r = c.get(f"/v1/scenes/{sid}/files/{entry}", headers=a)
    assert r.status_code == 200 and r.content == room_glb() and r.headers["content-type"] == "model/gltf-binary"
    assert_error(c.get(f"/v1/scenes/{sid}/files/{entry}", headers=b), 404)
    assert_error(c.get(f"/v1/scenes/{sid}/files/upload.bin", headers=a), 404)
    assert_error(c.get(f"/v1/scenes/{sid}/files/..%2F..%2Fprobebake.db", headers=a), 404)
    assert_error(c.get(f"/v1/scenes/{sid}/files/nothing.png", headers=a), 404)


def test_exports_over_http(make_client):
    c = make_client(bake_callable=REAL_RENDERER)
    sid = scene_id(c)
    r = c.post("/v1/bakes", json=bake_request(sid))
    bid = r.json()["id"]
    assert_error(c.get(f"/v1/bakes/{bid}/exports/gltf.zip"), 409, "not_ready")
    assert run_worker_once(c)
    assert c.get(f"/v1/bakes/{bid}").json()["status"] == "succeeded"
    for fmt, must in (("threejs", "lightprobegrid.json"), ("bevy", "v0.ktx2"), ("gltf", "probes.gltf")):
        r = c.get(f"/v1/bakes/{bid}/exports/{fmt}.zip")
        assert r.status_code == 200 and r.headers["content-type"] == "application/zip", r.text
        names = zipfile.ZipFile(io.BytesIO(r.content)).namelist()
        assert f"{bid}-{fmt}/{must}" in names, names
        one = c.get(f"/v1/bakes/{bid}/exports/{fmt}/{must}")
        assert one.status_code == 200 and len(one.content) > 0
    grid = c.get(f"/v1/bakes/{bid}/exports/threejs/lightprobegrid.json").json()
    assert grid["volumes"][0]["resolution"] == SMALL_VOLUME["resolution"]
    blob = c.get(f"/v1/bakes/{bid}/exports/threejs/lightprobegrid.bin").content
    assert len(blob) == grid["buffer"]["byteLength"]
    assert_error(c.get(f"/v1/bakes/{bid}/exports/unity.zip"), 404, "unknown_format")
    assert_error(c.get(f"/v1/bakes/{bid}/exports/threejs/nothing.bin"), 404)
    assert_error(c.get(f"/v1/bakes/{bid}/exports/threejs/..%2Fmanifest.json"), 404)
    assert_error(c.get("/v1/bakes/0123456789abcdef/exports/gltf.zip"), 404)
    folder = ctx_of(c).data_dir / "bakes" / bid / "exports"
    assert sorted(p.name for p in folder.iterdir()) == ["bevy", "gltf", "threejs"]


def test_docs_and_redoc_load_only_local_assets(make_client):
    c = make_client()
    schema = c.get("/openapi.json").json()
    for path in ("/v1/scenes", "/v1/bakes", "/v1/bakes/{bake_id}/exports/{fmt}.zip"):
        assert "get" in schema["paths"][path], path
    for route, asset in (("/docs", "swagger-ui/swagger-ui-bundle.js"), ("/redoc", "redoc/redoc.standalone.js")):
        r = c.get(route)
        if not vendored(asset):
            assert r.status_code == 503 and "make setup" in r.text
            pytest.skip("web assets not vendored (make setup)")
        assert r.status_code == 200
        urls = re.findall(r"""(?:src|href)=["']([^"']+)""", r.text) + re.findall(r"url: ?'([^']+)'", r.text)
        assert urls and all(u.startswith("/") for u in urls), urls
        assert "http://" not in r.text and "https://" not in r.text.replace("https://fastapi.tiangolo.com", "")
        for u in urls:
            if u.startswith("/static/"):
                assert c.get(u).status_code == 200, u
    versions = json.loads(c.get("/static/vendor/VERSIONS.json").text)
    assert set(versions) == {"three", "swagger-ui-dist", "redoc"}
