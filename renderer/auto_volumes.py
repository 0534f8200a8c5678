"""`"auto"` volumes that fit the scene: a lattice per enclosed space, plus one for the rest.

Design note. A file's bounds are a poor probe box: a living room with a yard and a foundation
spends most probes on the yard and inside the foundation, and a lattice that straddles a room's
walls puts probes outside it (in sunlight above the roof) into the cells of receivers inside.
So `auto` looks at the geometry first:

1. Sample the scene's bounds on a grid (ENCLOSURE_SAMPLES^3 cells over the bounds' volume,
   `sample_cell`: a 4 x 3 x 4 m room in a 30 x 30 m yard gets 0.44 m cells, not the 0.94 m
   of 32 on the longest axis, under which it had 55 enclosed cells, too few to count, and no
   lattice of its own: bench.sky's window room with `auto`, receivers 48% -> 5.9%) and cast
   ENCLOSURE_RAYS rays from every cell centre. A point whose rays mostly hit back faces is
   inside geometry (the classification's rule); one whose rays hit a surface in at least
   ENCLOSED_HIT_FRACTION of directions is *enclosed* (a room: it sees no sky), one with at
   least MOSTLY_ENCLOSED_HIT_FRACTION *mostly enclosed* (near a room's window or door).
2. Mostly enclosed cells joined to their 6-neighbours where no surface lies between them form
   enclosures when they hold an enclosed cell (`grown_enclosures`: a room whose window is half
   its wall keeps the cells near the window; a yard has no enclosed cell; two rooms either
   side of a thin wall are two); each one larger than
   MIN_ENCLOSURE_CELLS gets a volume: the box of its cells' centres, each face then moved out to
   the wall (rays from the face along its normal; capped at one sample cell), stopping just
   short of it: the border probes sit on the walls' inner side (placement pushes them off the
   surfaces, inwards) and the walls' receivers lie within the volume's skin (sampling gives a
   volume full weight within 0.05 cells of its box). Spacing: one for all enclosures,
   auto_probes_per_axis^3 probes over their total volume (a room split by partitions shares the
   budget of one room), priority 1, blend distance one cell: where the enclosure opens onto
   the rest of the scene it fades into the outdoor lattice, and beyond its walls, which its
   probes cannot see, sampling leaves the point to the outdoor lattice (a volume suppresses
   lower priorities only as far as its probes see the point).
3. Detail (adaptive density near objects, in the spirit of Unity's adaptive probe volumes):
   geometry inside an enclosure that is not its shell (furniture, blocks: triangles whose
   centroid lies more than DETAIL_SHELL_MARGIN cells inside the box) is marked on a grid of the
   enclosure's spacing; each 26-connected group of marked cells gets a lattice of half the
   spacing over its box grown by one enclosure cell (clipped to the enclosure), priority 2,
   blend distance one detail cell. Shadows and contact light next to objects change within a
   cell of the enclosure's lattice, which trilinear interpolation cannot follow (bench.receivers:
   the furnished room 9.5% -> 5.1% with hand-placed detail boxes, against 6.6% for the whole
   room at half the spacing, 2.2 x the probes). Their probes together are at most
   MAX_DETAIL_PROBE_FACTOR x the enclosures' (the detail spacing grows past it, up to
   DETAIL_MAX_SPACING x the enclosure's; groups that still do not fit are left out, largest
   first). A group whose grown box fills over DETAIL_MAX_SHARE of its enclosure gets none: objects
   spread all over a room call for a denser room lattice (auto_probes_per_axis), not a second
   one over the same box (Cornell room with its two blocks: 5.8% at 506 probes, 5.9% with such a
   lattice at 1,454). The sampling pass still reads at most 8 probes per volume and 3 volumes
   per point.
4. Geometry outside every enclosure (a yard, outer walls, an open courtyard) gets the old
   `auto` volume over the whole bounds (auto_probes_per_axis on the longest axis), priority 0,
   so enclosures win inside their box and the outdoor lattice lights everything else. A scene
   with no enclosure (open to the sky everywhere) gets only that volume, as before. After the
   classification its lattice points inside an enclosure's box are not captured
   (`retire_outdoor_probes`: inactive, reason `inside_enclosure`): a probe there, metres of
   cell away and with biases and depth texels to match, lit gaps that no enclosure probe sees.

With the rounding to whole probes (at least 2 per axis) the enclosures' total is capped at
MAX_ENCLOSURE_PROBE_FACTOR x auto_probes_per_axis^3 (their spacing grows uniformly past it).
Everything is deterministic (fixed directions, no random numbers), in the scene's local frame
(triangles_local = world - origin).

Tolerances (issue 15): every length is relative to the sample cell (`sample_cell`, a fraction
of the bounds' volume's cube root): the wall search (1.5 cells), WALL_INSET, the outdoor test (one cell); the ray
reach is 2 x the bounds' diagonal; thresholds are fractions of rays or of sampled cells. So the
same volumes come out (mapped by the transform) at any scale and offset: checked at 1e-4..1e5 and
1e5 m on cornell_room, two_rooms and furnished_house.
"""

from __future__ import annotations

import numpy as np

from .cancel import checkpoint
from .placement import INACTIVE, RELOCATED, VALID
from .sh import fibonacci_sphere

ENCLOSURE_SAMPLES = 32          # sample cells per axis of a cube of the bounds' volume
MAX_SAMPLE_REFINE = 4           # flat scenes: at most 4 x ENCLOSURE_SAMPLES on the longest axis
ENCLOSURE_RAYS = 48             # rays per sample point
ENCLOSED_HIT_FRACTION = 0.97    # share of rays that must hit a surface for "enclosed"
MOSTLY_ENCLOSED_HIT_FRACTION = 0.85  # cells joined to an enclosure (near its windows) hit this share
MIN_ENCLOSURE_CELLS = 64        # smaller enclosed pockets (under a sofa, behind a block) get none
MIN_ENCLOSURE_SHARE = 0.01      # nor do pockets under this share of the sampled cells
MAX_ENCLOSURE_PROBE_FACTOR = 2  # all enclosures together: at most this many x auto_probes_per_axis^3 probes
WALL_INSET = 0.01               # the box's faces end this fraction of a sample cell short of the wall
DETAIL_SHELL_MARGIN = 0.05      # x enclosure spacing: triangles this far inside the box are objects, not shell
MAX_DETAIL_PROBE_FACTOR = 4.0   # detail lattices together: at most this many x the enclosures' probes
DETAIL_MAX_SHARE = 0.5          # a group whose box fills more of its enclosure gets no detail lattice
DETAIL_MAX_SPACING = 0.75       # x enclosure spacing: the detail spacing grows to fit the budget up to this
DETAIL_PRIORITY = 2.0


def auto_probe_bound(bounds_probes: int, probes_per_axis: int, detail: bool) -> int:
    """The most probes `auto` can ask for: the bounds lattice's, the enclosures' cap and, with
    detail, MAX_DETAIL_PROBE_FACTOR x that cap (the service checks it before queueing)."""
    enclosures = MAX_ENCLOSURE_PROBE_FACTOR * probes_per_axis ** 3
    return int(bounds_probes + enclosures * (1 + (MAX_DETAIL_PROBE_FACTOR if detail else 0)))


def retire_outdoor_probes(plans: list) -> int:
    """Probes of `auto`'s outdoor lattice (priority 0) whose lattice point lies inside an
    enclosure's box (priority 1 volumes named auto_enclosure*) become inactive (state 2, reason
    `inside_enclosure`), in place on the ProbePlans; returns how many. The enclosure's own lattice
    covers its box; an outdoor probe there, three metres of cell away with biases and octahedral
    texels to match, saw into gaps no enclosure probe sees (behind a sofa 5 cm off its wall) and
    lit them: bench.receivers, furnished house auto 8.9% -> 7.0%. Outdoor probes outside the
    boxes still light the walls' outer faces and everything else."""
    boxes = [(p.volume.center, p.volume.rotation, p.volume.half_extents) for p in plans
             if p.volume.name.startswith("auto_enclosure")]
    retired = 0
    for plan in plans:
        if plan.volume.name != "auto" or not boxes:
            continue
        inside = np.zeros(len(plan.grid_positions), bool)
        for center, rotation, half in boxes:
            inside |= (np.abs((plan.grid_positions - center) @ rotation) < half).all(axis=1)
        hit = inside & ((plan.state == VALID) | (plan.state == RELOCATED))
        plan.state[hit] = INACTIVE
        plan.reasons["inside_enclosure"] = int(hit.sum())
        retired += int(hit.sum())
    return retired


def bounds_volume(bounds: np.ndarray, probes_per_axis: int, name: str = "auto") -> dict:
    """The old auto volume: the bounds (2, 3) with `probes_per_axis` on the longest axis, the same
    spacing on the others, the lattice inset by half a cell. Returns a volume spec."""
    lo, hi = np.asarray(bounds[0], float), np.asarray(bounds[1], float)
    size = hi - lo
    spacing = size.max() / probes_per_axis
    counts = np.maximum(np.round(size / spacing).astype(int), 1)
    resolution = np.maximum(counts, 2)
    half = np.where(counts >= 2, (size - size / counts) / 2, np.maximum(size, spacing) * 0.25)
    half = np.maximum(half, 1e-6 * size.max())
    return {"name": name, "center": ((lo + hi) / 2).tolist(), "half_extents": half.tolist(),
            "resolution": resolution.tolist()}


def sample_cell(size: np.ndarray) -> float:
    """The enclosure sample cell for bounds of `size` (3,): ENCLOSURE_SAMPLES^3 cells over the
    bounds' volume (each side counted as at least 1/ENCLOSURE_SAMPLES of the longest), so a flat,
    wide scene (a 4 x 3 x 4 m room in a 30 x 30 m yard) samples its rooms as finely as a cubic
    one; at most MAX_SAMPLE_REFINE x finer than ENCLOSURE_SAMPLES on the longest axis."""
    longest = float(np.max(size))
    sides = np.maximum(np.asarray(size, float), longest / ENCLOSURE_SAMPLES)
    cell = float(np.cbrt(np.prod(sides))) / ENCLOSURE_SAMPLES
    return max(cell, longest / (MAX_SAMPLE_REFINE * ENCLOSURE_SAMPLES))


def enclosure_samples(caster, lo_local: np.ndarray, size: np.ndarray, backface_threshold: float):
    """Sample grid over the box lo_local + [0, size]: -> (dims (3,) int, cell (float), enclosed
    (nz, ny, nx) bool, centres (nz, ny, nx, 3) local)."""
    cell = sample_cell(size)
    dims = np.maximum(np.ceil(size / cell - 1e-9).astype(np.int64), 1)
    axes = [lo_local[k] + (np.arange(dims[k]) + 0.5) * (size[k] / dims[k]) for k in range(3)]
    z, y, x = np.meshgrid(axes[2], axes[1], axes[0], indexing="ij")
    centres = np.stack([x, y, z], axis=-1)
    pts = centres.reshape(-1, 3)
    dirs = fibonacci_sphere(ENCLOSURE_RAYS)
    reach = 2.0 * float(np.linalg.norm(size))
    hit = np.zeros(len(pts))
    back = np.zeros(len(pts))
    chunk = max(1, (1 << 20) // ENCLOSURE_RAYS)
    for start in range(0, len(pts), chunk):
        checkpoint()
        p = pts[start:start + chunk]
        o = np.repeat(p, ENCLOSURE_RAYS, axis=0)
        d = np.tile(dirs, (len(p), 1))
        hits = caster.trace(o, d, t_min=0.0, t_max=reach, ties="back")   # an inside test (renderer/raycast.py)
        h = hits.hit.reshape(len(p), ENCLOSURE_RAYS)
        b = (hits.hit & hits.back).reshape(len(p), ENCLOSURE_RAYS)
        hit[start:start + len(p)] = h.mean(axis=1)
        back[start:start + len(p)] = b.mean(axis=1)
    inside = back > backface_threshold
    shape = tuple(dims[::-1])
    enclosed = ((~inside) & (hit >= ENCLOSED_HIT_FRACTION)).reshape(shape)
    mostly = ((~inside) & (hit >= MOSTLY_ENCLOSED_HIT_FRACTION)).reshape(shape)
    return dims, cell, enclosed, mostly, centres


def grown_enclosures(caster, enclosed: np.ndarray, mostly: np.ndarray,
                     centres: np.ndarray) -> tuple[np.ndarray, int]:
    """Enclosures with their mostly-enclosed cells (nz, ny, nx) bool each: the connected groups
    of `mostly` cells (enclosure_labels) that hold at least one `enclosed` cell, so a room
    with a wide window keeps the cells near it (a few per cent of their rays leave through it)
    and an open yard, which has no enclosed cell, stays out. -> labels (-1 outside), count."""
    labels, count = enclosure_labels(caster, mostly, centres)
    seeded = np.unique(labels[enclosed & (labels >= 0)])
    remap = np.full(count + 1, -1, np.int64)
    remap[seeded] = np.arange(len(seeded))
    return np.where(labels >= 0, remap[labels], -1), int(len(seeded))


def enclosure_labels(caster, enclosed: np.ndarray, centres: np.ndarray) -> tuple[np.ndarray, int]:
    """Connected enclosures: enclosed sample cells (nz, ny, nx) joined to their 6-neighbours
    unless a surface lies between the two centres (one ray each), so two rooms either side of a
    thin wall are two enclosures. -> labels (nz, ny, nx) int (-1 outside) and their count."""
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components

    index = np.full(enclosed.shape, -1, np.int64)
    index[enclosed] = np.arange(int(enclosed.sum()))
    rows, cols = [], []
    for axis in range(3):          # array axes are (z, y, x)
        a = [slice(None)] * 3
        b = [slice(None)] * 3
        a[axis], b[axis] = slice(0, -1), slice(1, None)
        both = enclosed[tuple(a)] & enclosed[tuple(b)]
        if not both.any():
            continue
        pa, pb = centres[tuple(a)][both], centres[tuple(b)][both]
        step = pb - pa
        length = np.linalg.norm(step, axis=1)
        hits = caster.trace(pa, step / length[:, None], t_min=0.0, t_max=length, any_hit=True)
        open_pair = ~hits.hit
        rows.append(index[tuple(a)][both][open_pair])
        cols.append(index[tuple(b)][both][open_pair])
    n = int(enclosed.sum())
    labels = np.full(enclosed.shape, -1, np.int64)
    if n == 0:
        return labels, 0
    r = np.concatenate(rows) if rows else np.zeros(0, np.int64)
    c = np.concatenate(cols) if cols else np.zeros(0, np.int64)
    graph = coo_matrix((np.ones(len(r)), (r, c)), shape=(n, n))
    count, which = connected_components(graph, directed=False)
    labels[enclosed] = which
    return labels, int(count)


def _wall_distance(caster, face_points: np.ndarray, normal: np.ndarray, limit: float) -> float:
    """Distance from a box face (points (M, 3) on it) to the wall along `normal`: the 75th
    percentile of the hits within `limit` (furniture against the wall is nearer and takes less
    of the face than the wall), 0 when fewer than a quarter hit."""
    hits = caster.trace(face_points, np.broadcast_to(normal, face_points.shape), t_min=0.0, t_max=limit)
    t = hits.t[hits.hit]
    if len(t) < max(1, len(face_points) // 4):
        return 0.0
    return float(np.percentile(t, 75))


def _face_points(lo: np.ndarray, hi: np.ndarray, axis: int, side: int, count: int = 7) -> np.ndarray:
    """(count^2, 3) points spread over one face of the box lo..hi (inset 10% from its edges)."""
    others = [k for k in range(3) if k != axis]
    u = np.linspace(0.1, 0.9, count)
    a, b = np.meshgrid(u, u, indexing="ij")
    pts = np.zeros((count * count, 3))
    pts[:, axis] = hi[axis] if side > 0 else lo[axis]
    pts[:, others[0]] = lo[others[0]] + a.ravel() * (hi[others[0]] - lo[others[0]])
    pts[:, others[1]] = lo[others[1]] + b.ravel() * (hi[others[1]] - lo[others[1]])
    return pts


def auto_volume_specs(triangles_local: np.ndarray, bounds: np.ndarray, origin: np.ndarray, caster,
                      probes_per_axis: int, backface_threshold: float = 0.25,
                      detail: bool = True) -> tuple[list[dict], dict]:
    """The `"auto"` volume specs (world coordinates) and a report for stats.json.

    triangles_local : (T, 3, 3) triangles minus `origin`; bounds : (2, 3) world; caster : a
    RayCaster over triangles_local."""
    lo, hi = np.asarray(bounds[0], float), np.asarray(bounds[1], float)
    size = hi - lo
    dims, cell, enclosed, mostly, centres = enclosure_samples(caster, lo - origin, size, backface_threshold)
    labels, count = grown_enclosures(caster, enclosed, mostly, centres)
    boxes = []
    smallest = max(MIN_ENCLOSURE_CELLS, MIN_ENCLOSURE_SHARE * labels.size)
    for k in range(count):
        mask = labels == k
        if mask.sum() < smallest:
            continue
        c = centres[mask]
        box_lo, box_hi = c.min(axis=0), c.max(axis=0)
        for axis in range(3):
            for side in (-1, 1):
                normal = np.zeros(3)
                normal[axis] = side
                t = _wall_distance(caster, _face_points(box_lo, box_hi, axis, side), normal, 1.5 * cell)
                grow = max(min(t, cell) - WALL_INSET * cell, 0.0) if t > 0 else 0.5 * cell
                if side > 0:
                    box_hi[axis] += grow
                else:
                    box_lo[axis] -= grow
        boxes.append((box_lo, box_hi, int(mask.sum())))
    specs: list[dict] = []
    report = {"sample_cell": cell, "sample_dims": dims.tolist(), "enclosed_samples": int(enclosed.sum()),
              "enclosures": []}
    if boxes:
        target = probes_per_axis ** 3
        volumes = np.array([float(np.prod(b[1] - b[0])) for b in boxes])
        spacing = float(np.cbrt(volumes.sum() / target))   # one spacing: the enclosures share the budget

        def lattice_counts(step: float) -> list[np.ndarray]:
            return [np.maximum(np.round((b[1] - b[0]) / step).astype(int), 2) for b in boxes]

        counts = lattice_counts(spacing)
        cap = MAX_ENCLOSURE_PROBE_FACTOR * target            # rounding and 2-probe minimums add some
        while sum(int(np.prod(c)) for c in counts) > cap:
            spacing *= 1.1
            counts = lattice_counts(spacing)
        for i, ((b_lo, b_hi, n_cells), res) in enumerate(zip(boxes, counts, strict=True)):
            w_lo, w_hi = b_lo + origin, b_hi + origin
            cell_size = float(((w_hi - w_lo) / np.maximum(res - 1, 1)).max())
            specs.append({"name": f"auto_enclosure{i}", "min": w_lo.tolist(), "max": w_hi.tolist(),
                          "resolution": res.tolist(), "priority": 1.0, "blend_distance": cell_size})
            report["enclosures"].append({"min": w_lo.tolist(), "max": w_hi.tolist(), "samples": n_cells,
                                         "resolution": res.tolist()})
        if detail:
            base = sum(int(np.prod(c)) for c in counts)
            groups = [(b_lo, b_hi, box) for b_lo, b_hi, _ in boxes
                      for box in object_groups(triangles_local, b_lo, b_hi, spacing)]
            details, detail_spacing = detail_lattices(groups, spacing, MAX_DETAIL_PROBE_FACTOR * base)
            for j, (d_lo, d_hi, res) in enumerate(details):
                specs.append({"name": f"auto_detail{j}", "min": (d_lo + origin).tolist(),
                              "max": (d_hi + origin).tolist(), "resolution": res.tolist(),
                              "priority": DETAIL_PRIORITY, "blend_distance": detail_spacing})
            report["detail"] = {"groups": len(groups), "volumes": len(details), "spacing": detail_spacing,
                                "probes": int(sum(int(np.prod(r)) for _, _, r in details)),
                                "left_out": len(groups) - len(details)}
    outdoor = _outdoor_area_fraction(triangles_local, boxes, cell)
    report["outdoor_area_fraction"] = outdoor
    if not boxes or outdoor > 0.01:
        specs.append({**bounds_volume(bounds, probes_per_axis), "priority": 0.0})
    return specs, report


def _outdoor_area_fraction(triangles_local: np.ndarray, boxes: list, cell: float) -> float:
    """Share of the scene's triangle area whose centroids lie outside every enclosure box grown
    by one sample cell."""
    tri = np.asarray(triangles_local, float)
    area = 0.5 * np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=1)
    if not boxes or area.sum() <= 0:
        return 1.0
    centroid = tri.mean(axis=1)
    inside = np.zeros(len(tri), bool)
    for b_lo, b_hi, _ in boxes:
        inside |= ((centroid >= b_lo - cell) & (centroid <= b_hi + cell)).all(axis=1)
    return float(area[~inside].sum() / area.sum())


def _triangle_samples(tri: np.ndarray, step: float) -> tuple[np.ndarray, np.ndarray]:
    """Points on triangles (T, 3, 3) no farther apart than about `step` along their edges:
    (P, 3) points and (P,) the index of their triangle."""
    edge = np.linalg.norm(tri[:, [1, 2, 0]] - tri, axis=2).max(axis=1)
    steps = np.clip(np.ceil(edge / step), 1, 64).astype(int)
    pts, owner = [], []
    for n in np.unique(steps):
        rows = np.nonzero(steps == n)[0]
        i, j = np.meshgrid(np.arange(n + 1), np.arange(n + 1), indexing="ij")
        keep = i + j <= n
        u, v = i[keep] / n, j[keep] / n                                   # (K,)
        t = tri[rows]
        p = t[:, None, 0] + u[None, :, None] * (t[:, None, 1] - t[:, None, 0]) \
            + v[None, :, None] * (t[:, None, 2] - t[:, None, 0])          # (R, K, 3)
        pts.append(p.reshape(-1, 3))
        owner.append(np.repeat(rows, len(u)))
    return np.concatenate(pts), np.concatenate(owner)


def _connected_groups(occupied: np.ndarray) -> tuple[np.ndarray, int]:
    """26-connected labels (-1: empty) of a boolean grid and their count."""
    labels = np.where(occupied, np.arange(occupied.size).reshape(occupied.shape), occupied.size)
    while True:
        padded = np.pad(labels, 1, constant_values=occupied.size)
        low = labels.copy()
        for dz in (-1, 0, 1):
            for dy in (-1, 0, 1):
                for dx in (-1, 0, 1):
                    shifted = padded[1 + dz:padded.shape[0] - 1 + dz, 1 + dy:padded.shape[1] - 1 + dy,
                                     1 + dx:padded.shape[2] - 1 + dx]
                    low = np.minimum(low, shifted)
        low = np.where(occupied, low, occupied.size)
        if np.array_equal(low, labels):
            break
        labels = low
    roots, dense = np.unique(labels[occupied], return_inverse=True)
    out = np.full(occupied.shape, -1, np.int64)
    out[occupied] = dense
    return out, len(roots)


def object_groups(triangles_local: np.ndarray, box_lo: np.ndarray, box_hi: np.ndarray,
                  spacing: float) -> list[tuple[np.ndarray, np.ndarray]]:
    """Boxes (lo, hi) (3,) each, local frame, around the groups of objects inside an enclosure
    box: triangles whose centroid lies DETAIL_SHELL_MARGIN x spacing inside it, sampled on a
    grid of `spacing` cells; 26-connected cells form a group; its box is its points' bounds grown
    by one `spacing`, clipped to the enclosure (left out past DETAIL_MAX_SHARE of its volume)."""
    tri = np.asarray(triangles_local, float)
    margin = DETAIL_SHELL_MARGIN * spacing
    centroid = tri.mean(axis=1)
    inside = ((centroid > box_lo + margin) & (centroid < box_hi - margin)).all(axis=1)
    if not inside.any():
        return []
    pts, _ = _triangle_samples(tri[inside], 0.5 * spacing)
    pts = pts[((pts >= box_lo) & (pts <= box_hi)).all(axis=1)]
    if not len(pts):
        return []
    dims = np.maximum(np.ceil((box_hi - box_lo) / spacing).astype(int), 1)
    cell = np.minimum(((pts - box_lo) / spacing).astype(int), dims - 1)
    occupied = np.zeros(dims[::-1], bool)                               # (z, y, x)
    occupied[cell[:, 2], cell[:, 1], cell[:, 0]] = True
    labels, count = _connected_groups(occupied)
    group = labels[cell[:, 2], cell[:, 1], cell[:, 0]]
    out = []
    whole = float(np.prod(box_hi - box_lo))
    for g in range(count):
        p = pts[group == g]
        lo, hi = np.maximum(p.min(axis=0) - spacing, box_lo), np.minimum(p.max(axis=0) + spacing, box_hi)
        if np.prod(hi - lo) <= DETAIL_MAX_SHARE * whole:
            out.append((lo, hi))
    return out


def detail_lattices(groups: list, spacing: float, budget: float) -> tuple[list, float]:
    """Lattices (lo, hi, resolution (3,) int) for the object groups [(enclosure lo, hi, (box lo,
    hi))] at half the enclosure spacing, grown (x 1.1 steps) up to DETAIL_MAX_SPACING x spacing
    while their probes exceed the budget; then the largest groups are left out until they fit.
    Returns the lattices and the detail spacing."""
    if not groups:
        return [], 0.5 * spacing

    def counts(step: float) -> list[np.ndarray]:
        return [np.maximum(np.round((hi - lo) / step).astype(int) + 1, 2) for _, _, (lo, hi) in groups]

    step = 0.5 * spacing
    res = counts(step)
    while sum(int(np.prod(r)) for r in res) > budget and step * 1.1 <= DETAIL_MAX_SPACING * spacing:
        step *= 1.1
        res = counts(step)
    order = np.argsort([int(np.prod(r)) for r in res], kind="stable")   # smallest first
    kept, total = [], 0
    for i in order:
        n = int(np.prod(res[i]))
        if total + n > budget:
            break
        kept.append(int(i))
        total += n
    return [(groups[i][2][0], groups[i][2][1], res[i]) for i in sorted(kept)], step
