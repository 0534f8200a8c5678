"""Issue 15: the same probe states, SH and receiver irradiance at any scale and any distance from
the world origin (a small case of bench/stability.py's sweep, through the same functions)."""

import pytest

from bench.stability import bake_case, compare, room_with_blocks_case, two_rooms_case

CASES = {"room_with_blocks": room_with_blocks_case, "two_rooms": two_rooms_case}
TRANSFORMS = [(1e-3, (0.0, 0.0, 0.0)), (1e3, (0.0, 0.0, 0.0)), (1.0, (8e3, -2e3, 6e3)), (1.0, (1e4, -3e3, 7e3))]


@pytest.fixture(scope="module")
def references(tmp_path_factory):
    out = {}
    for name, make in CASES.items():
        case = make()
        out[name] = (case, bake_case(case, 1.0, (0.0, 0.0, 0.0), tmp_path_factory.mktemp(f"{name}_ref")))
    return out


@pytest.mark.parametrize("scale,offset", TRANSFORMS, ids=["scale_1e-3", "scale_1e3", "offset_8e3", "offset_1e4"])
@pytest.mark.parametrize("name", list(CASES))
def test_states_sh_and_irradiance_do_not_depend_on_scale_or_offset(references, tmp_path, name, scale, offset):
    case, ref = references[name]
    assert sum(int((s == 1).sum()) for s in ref["states"]) or name != "room_with_blocks", \
        "the room's lattice should relocate the probes inside its blocks"
    got = bake_case(case, scale, offset, tmp_path / "bake")
    r = compare(ref, got)
    assert r["nan"] == 0
    assert r["state_flips"] == 0, r["flipped"]
    sh_tol = 2e-3 if max(abs(o) for o in offset) >= 1e4 else 1e-3
    assert r["sh_rel_max"] < sh_tol, r
    assert r["irr_rel_max"] < 1e-3, r
