"""Issue 13: the OpenAPI schema fuzzed against the app in process (schemathesis, bounded examples).

Every operation gets up to MAX_EXAMPLES generated requests, valid and invalid, with GLB / zip
upload bodies drawn from a custom strategy (a real scene, broken and truncated GLBs, zips with and
without their files, random bytes). Each response is checked by schemathesis: no 5xx, status code
and content type documented, the body matches the documented schema.
"""

from __future__ import annotations

import io
import struct
import tempfile
import zipfile
from pathlib import Path

import pytest

schemathesis = pytest.importorskip("schemathesis")
from hypothesis import HealthCheck, settings  # noqa: E402
from hypothesis import strategies as st  # noqa: E402

from service.app import create_app  # noqa: E402
from service.settings import Settings  # noqa: E402
from tests.test_service_support import FAKE_CALLABLE, room_glb  # noqa: E402

MAX_EXAMPLES = 15
# positive_data_acceptance is left out: the schema cannot say that an upload must be a valid GLB or zip,
# that a camera's eye and target differ, or that points and normals have one length; such requests
# are schema-valid and rightly refused (4xx with the error body, which the other checks do verify)
EXCLUDED = [schemathesis.checks.positive_data_acceptance]


def _zip(files: dict[str, bytes]) -> bytes:
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w", zipfile.ZIP_DEFLATED) as zf:
        for name, data in files.items():
            zf.writestr(name, data)
    return buf.getvalue()


def _upload_bodies() -> list[bytes]:
    glb = room_glb(tag=0.05)
    json_len = struct.unpack_from("<I", glb, 12)[0]
    off_by_one = bytearray(glb)
    struct.pack_into("<I", off_by_one, 12, json_len + 1)
    gltf = glb[20:20 + json_len]
    return [glb, glb[: len(glb) // 2], bytes(off_by_one), b"glTF" + bytes(16),
            _zip({"scene.gltf": gltf}), _zip({"a.gltf": b"{}", "b.gltf": b"{}"}), _zip({"x.txt": b"hello"}),
            _zip({"scene.glb": glb})]


UPLOADS = st.one_of(st.sampled_from(_upload_bodies()), st.binary(max_size=512),
                    st.sampled_from(_upload_bodies()).flatmap(
                        lambda b: st.integers(0, len(b) - 1).map(lambda i: b[:i] + bytes([b[i] ^ 0xFF]) + b[i + 1:])))
schemathesis.openapi.media_type("model/gltf-binary", UPLOADS)
schemathesis.openapi.media_type("application/zip", UPLOADS)

_DATA = Path(tempfile.mkdtemp(prefix="probebake-schemathesis-"))
APP = create_app(Settings(data=_DATA, workers=0, bake_callable=FAKE_CALLABLE))
schema = schemathesis.openapi.from_asgi("/openapi.json", APP)


# /healthz answers 503 by design here (no worker runs in this app): its states are tested elsewhere
@schema.exclude(path="/healthz").parametrize()
@settings(max_examples=MAX_EXAMPLES, deadline=None, suppress_health_check=list(HealthCheck), derandomize=True)
def test_api_conforms_to_its_schema(case):
    case.call_and_validate(excluded_checks=EXCLUDED)
