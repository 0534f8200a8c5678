"""The glTF node graph: scene roots, graph checks, instance counting, transforms, the walk
and EXT_mesh_gpu_instancing.

A node may be reached through several parents (glTF asks for a tree; each parent then
instances it), so the number of node instances can grow exponentially with the file's
size. `check_node_graph` rejects cycles and duplicate children, and `subtree_totals`
counts instances (or instanced triangles) once per node in post-order, without expanding
the DAG, so `check_instance_budget` refuses a hostile graph before the walk starts.
"""

from __future__ import annotations

from collections.abc import Iterator, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from renderer.gltf.accessors import AccessorReader
from renderer.gltf.checks import as_dict, as_floats, as_int, as_list, entry, section
from renderer.scene_types import SceneError, TooManyTriangles

MAX_NODE_VISITS = 1_000_000       # node instances reached from the scene roots


# --------------------------------------------------------------------------- transforms

def quaternions_to_matrices(q: np.ndarray) -> np.ndarray:
    """(N, 4) quaternions (x, y, z, w), normalised here -> (N, 3, 3) rotation matrices."""
    q = np.asarray(q, dtype=np.float64).reshape(-1, 4)
    norm = np.linalg.norm(q, axis=1, keepdims=True)
    if np.any(norm == 0):
        raise SceneError("a rotation quaternion is all zeros")
    x, y, z, w = (q / norm).T
    return np.stack([
        np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)], axis=-1),
        np.stack([2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)], axis=-1),
        np.stack([2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)], axis=-1),
    ], axis=1)


def trs_matrices(translation: np.ndarray, rotation: np.ndarray, scale: np.ndarray) -> np.ndarray:
    """(N, 3), (N, 4) xyzw, (N, 3) -> (N, 4, 4) matrices T * R * S."""
    rot = quaternions_to_matrices(rotation)
    m = np.zeros((len(rot), 4, 4))
    m[:, :3, :3] = rot * np.asarray(scale, np.float64).reshape(-1, 1, 3)
    m[:, :3, 3] = np.asarray(translation, np.float64).reshape(-1, 3)
    m[:, 3, 3] = 1.0
    return m


def local_matrix(node: dict, where: str) -> np.ndarray:
    """(4, 4) local transform of a node from `matrix` (column-major) or TRS."""
    if "matrix" in node:
        return as_floats(node["matrix"], 16, f"{where}.matrix").reshape(4, 4).T
    t = as_floats(node.get("translation", [0, 0, 0]), 3, f"{where}.translation")
    r = as_floats(node.get("rotation", [0, 0, 0, 1]), 4, f"{where}.rotation")
    s = as_floats(node.get("scale", [1, 1, 1]), 3, f"{where}.scale")
    if not np.any(r):
        raise SceneError(f"{where}.rotation is all zeros")
    return trs_matrices(t[None], r[None], s[None])[0]


def instance_matrices(node: dict, extensions: dict, where: str, accessors: AccessorReader) -> np.ndarray | None:
    """(N, 4, 4) EXT_mesh_gpu_instancing local instance transforms of a node, or None."""
    if "EXT_mesh_gpu_instancing" not in extensions:
        return None
    iwhere = f"{where}.EXT_mesh_gpu_instancing"
    ext = as_dict(extensions["EXT_mesh_gpu_instancing"], iwhere)
    attrs = as_dict(ext.get("attributes", {}), f"{iwhere}.attributes")
    columns = {}
    for key, ncomp in (("TRANSLATION", 3), ("ROTATION", 4), ("SCALE", 3)):
        if key in attrs:
            values = accessors.accessor(attrs[key], f"{iwhere}.{key}")
            if values.shape[1] != ncomp:
                raise SceneError(f"{iwhere}.{key} must be a VEC{ncomp} accessor")
            if not np.isfinite(values).all():
                raise SceneError(f"{iwhere}.{key} holds NaN or Inf")
            columns[key] = values.astype(np.float64)
    counts = {len(v) for v in columns.values()}
    if not counts:
        return None
    if len(counts) > 1:
        raise SceneError(f"{iwhere}: TRANSLATION, ROTATION and SCALE have different counts")
    n = counts.pop()
    return trs_matrices(columns.get("TRANSLATION", np.zeros((n, 3))),
                        columns.get("ROTATION", np.tile([0.0, 0.0, 0.0, 1.0], (n, 1))),
                        columns.get("SCALE", np.ones((n, 3))))


# --------------------------------------------------------------------------- the graph

def node_children(gltf: dict, index: int) -> list[int]:
    """Checked child indices of node `index`."""
    nodes = section(gltf, "nodes")
    node = as_dict(nodes[index], f"nodes[{index}]")
    return [as_int(c, f"nodes[{index}].children[]", 0, len(nodes))
            for c in as_list(node.get("children", []), f"nodes[{index}].children")]


def scene_roots(gltf: dict, warnings: list[str]) -> list[int]:
    """Root node indices of the default scene (of every parentless node if there is no scene)."""
    scenes = section(gltf, "scenes")
    nodes = section(gltf, "nodes")
    if "scene" in gltf or scenes:
        index, scene = entry(gltf, "scenes", gltf.get("scene", 0), "scene")
        roots = as_list(scene.get("nodes", []), f"scenes[{index}].nodes")
        return [as_int(n, f"scenes[{index}].nodes[]", 0, len(nodes)) for n in roots]
    children = {c for i in range(len(nodes)) for c in node_children(gltf, i)}
    if nodes:
        warnings.append("the file defines no scene: every root node is loaded")
    return [i for i in range(len(nodes)) if i not in children]


@dataclass
class NodeGraph:
    """children : per node, its checked child indices (no duplicates; acyclic overall).
    postorder : every node index once, each after all of its descendants."""

    children: list[list[int]]
    postorder: list[int] = field(default_factory=list)


def check_node_graph(gltf: dict, warnings: list[str]) -> NodeGraph:
    """Reject duplicate children and cycles (iterative DFS, no recursion); warn on shared children."""
    n = len(section(gltf, "nodes"))
    children = [node_children(gltf, i) for i in range(n)]
    for i, c in enumerate(children):
        if len(set(c)) != len(c):
            dup = next(x for x in c if c.count(x) > 1)
            raise SceneError(f"nodes[{i}].children lists node {dup} {c.count(dup)} times "
                             "(each child may appear once)")
    parents = np.zeros(n, dtype=np.int64)
    for c in children:
        parents[c] += 1
    if np.any(parents > 1):
        warnings.append(f"node(s) {np.flatnonzero(parents > 1)[:5].tolist()} have several parents "
                        "(glTF requires a tree); each parent instances them")
    graph = NodeGraph(children)
    state = np.zeros(n, dtype=np.int8)  # 0 unseen, 1 on the current path, 2 done
    for start in range(n):
        if state[start]:
            continue
        state[start] = 1
        stack = [(start, iter(children[start]))]
        while stack:
            node, it = stack[-1]
            child = next(it, None)
            if child is None:
                state[node] = 2
                graph.postorder.append(node)
                stack.pop()
            elif state[child] == 1:
                path = [s[0] for s in stack]
                cycle = path[path.index(child):] + [child]
                raise SceneError("node hierarchy has a cycle: nodes " + " -> ".join(map(str, cycle)))
            elif state[child] == 0:
                state[child] = 1
                stack.append((child, iter(children[child])))
    return graph


def subtree_totals(graph: NodeGraph, per_node: Sequence[int], limit: int) -> list[int]:
    """(n_nodes,) sum of `per_node` over every node instance in each node's subtree, the
    node itself included, computed once per node (each child list read once), capped at
    limit + 1 so that the integers stay small however deep the sharing goes."""
    totals = [0] * len(graph.children)
    for node in graph.postorder:
        total = per_node[node] + sum(totals[c] for c in graph.children[node])
        totals[node] = min(total, limit + 1)
    return totals


def instanced_total(graph: NodeGraph, roots: Sequence[int], per_node: Sequence[int], limit: int) -> int:
    """Sum of `per_node` over every node instance reached from `roots`, capped at limit + 1."""
    totals = subtree_totals(graph, per_node, limit)
    return min(sum(totals[r] for r in roots), limit + 1)


def check_instance_budget(graph: NodeGraph, roots: Sequence[int], triangles_per_node: Sequence[int],
                          max_triangles: int) -> None:
    """Refuse, before any walk, a graph that instantiates more than MAX_NODE_VISITS nodes or
    more than `max_triangles` triangles (`triangles_per_node`: each node's own, instancing included)."""
    if instanced_total(graph, roots, [1] * len(graph.children), MAX_NODE_VISITS) > MAX_NODE_VISITS:
        raise SceneError(f"the node tree instantiates more than {MAX_NODE_VISITS} nodes")
    if instanced_total(graph, roots, triangles_per_node, max_triangles) > max_triangles:
        raise TooManyTriangles(f"scene has more than {max_triangles} triangles (limit max_triangles)")


def walk_nodes(gltf: dict, graph: NodeGraph, roots: Sequence[int]) -> Iterator[tuple[int, dict, np.ndarray, str]]:
    """Depth-first over every node instance reached from `roots`, children in list order:
    (node index, node JSON, (4, 4) world matrix, "nodes[i]"). Local matrices are parsed
    once per node."""
    nodes = section(gltf, "nodes")
    local: dict[int, np.ndarray] = {}
    stack: list[tuple[int, Any]] = [(r, np.eye(4)) for r in reversed(roots)]
    while stack:
        index, parent = stack.pop()
        where = f"nodes[{index}]"
        node = as_dict(nodes[index], where)
        with np.errstate(over="ignore", invalid="ignore"):  # checked where it is used
            if index not in local:
                local[index] = local_matrix(node, where)
            world = parent @ local[index]
        yield index, node, world, where
        stack.extend((c, world) for c in reversed(graph.children[index]))
