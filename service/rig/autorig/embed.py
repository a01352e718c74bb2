"""Discrete embedding of a skeleton into the interior graph (Pinocchio's second step).

The compressed skeleton (joints of degree other than 2) is placed on graph nodes by minimising a
sum of penalties, Pinocchio's list with fixed weights:

* length: the graph distance between a bone's ends against the chain's length in the skeleton,
  scaled to the mesh (its height); too short bones cost more than too long ones;
* orientation: the bone's direction against the skeleton's (1 - cos);
* placement: each joint's height in the body and distance from the symmetry plane against the
  skeleton's (a weak hint: it breaks ties between equally good chains);
* fat joints (hips, shoulders) on large spheres; feet near the floor;
* symmetry: a left joint's mirror image near its right counterpart, and their chains equally long.

The hints are derived from the mesh, not given: the scale from its height, the floor from its
lowest point, the symmetry plane from its centroid. The search is branch-and-bound over the branch
joints (the K best candidates of each, bounded by the best complete embedding found), with the
leaves given the branch joints solved exactly (left/right pairs jointly). Degree-2 joints are then
placed along the graph's shortest path of their chain at the skeleton's arc-length proportions.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.sparse.csgraph import dijkstra

from service.rig.autorig.medial import InteriorGraph
from service.rig.autorig.skeleton import Skeleton, compressed

__all__ = ["Embedding", "embed_skeleton", "Frame", "body_frame", "NotHumanoid"]

WEIGHTS = {"length": 4.0, "short": 8.0, "orientation": 2.0, "placement": 6.0, "fat": 1.0, "floor": 6.0,
           "symmetry": 6.0}
BRANCH_CANDIDATES = 10
LEAF_CANDIDATES = 8
REFERENCE_MESH_HEIGHT = 1.666  # the base mesh the skeleton was taken from (its body, standing)
MAX_PENALTY = 12.0  # an embedding costing more is not a humanoid in the skeleton's pose family


class NotHumanoid(ValueError):
    """No embedding of the skeleton fits the mesh's interior."""


@dataclass(frozen=True)
class Frame:
    """The hints: the mesh's floor height, symmetry plane (x = centre_x) and scale to the skeleton."""

    floor: float
    centre_x: float
    scale: float


@dataclass(frozen=True)
class Embedding:
    """Joint positions [J, 3] of every skeleton joint, the graph node of each compressed joint, the
    node path of each chain, and the total penalty."""

    positions: np.ndarray
    nodes: dict[int, int]
    paths: dict[int, np.ndarray]
    penalty: float


def body_frame(vertices: np.ndarray) -> Frame:
    """The hints from the surface vertices [V, 3] (Y up, facing +Z)."""
    lo, hi = vertices.min(axis=0), vertices.max(axis=0)
    return Frame(floor=float(lo[1]), centre_x=float(vertices[:, 0].mean()),
                 scale=float((hi[1] - lo[1]) / REFERENCE_MESH_HEIGHT))


def _chain_length(skeleton: Skeleton, chain: list[int]) -> float:
    pts = skeleton.positions[[skeleton.parents[chain[0]]] + chain]
    return float(np.linalg.norm(np.diff(pts, axis=0), axis=1).sum())


class _Costs:
    """Penalty vectors over all graph nodes, for one joint given its parent's node."""

    def __init__(self, graph: InteriorGraph, skeleton: Skeleton, frame: Frame):
        self.graph, self.skeleton, self.frame = graph, skeleton, frame
        self.adjacency = graph.adjacency()
        self._geodesic: dict[int, tuple[np.ndarray, np.ndarray]] = {}
        height = (graph.nodes[:, 1] - frame.floor) / frame.scale
        side = (graph.nodes[:, 0] - frame.centre_x) / frame.scale
        self.relative = np.stack([side, height], axis=1)  # skeleton units

    def geodesic(self, node: int) -> tuple[np.ndarray, np.ndarray]:
        if node not in self._geodesic:
            dist, pred = dijkstra(self.adjacency, indices=node, return_predecessors=True)
            self._geodesic[node] = (dist, pred)
        return self._geodesic[node]

    def unary(self, joint: int) -> np.ndarray:
        s, ref = self.skeleton, self.skeleton.positions[joint]
        cost = WEIGHTS["placement"] * np.sum((self.relative - ref[:2]) ** 2, axis=1) / 0.05
        name = s.names[joint]
        if name in s.fat:
            cost -= WEIGHTS["fat"] * self.graph.radii / self.graph.radii.max()
        if name in s.feet:
            cost += WEIGHTS["floor"] * np.maximum(self.relative[:, 1] - ref[1], 0.0) / 0.05
        return cost

    def bone(self, chain: list[int], parent_node: int) -> np.ndarray:
        s = self.skeleton
        joint, parent = chain[-1], s.parents[chain[0]]
        dist, _ = self.geodesic(parent_node)
        expected = _chain_length(s, chain) * self.frame.scale
        ratio = dist / expected - 1.0
        cost = WEIGHTS["length"] * ratio**2 + WEIGHTS["short"] * np.minimum(ratio, 0.0) ** 2
        ref = s.positions[joint] - s.positions[parent]
        vec = self.graph.nodes - self.graph.nodes[parent_node]
        cos = vec @ ref / np.maximum(np.linalg.norm(vec, axis=1) * np.linalg.norm(ref), 1e-12)
        cost += WEIGHTS["orientation"] * (1.0 - cos)
        cost[~np.isfinite(dist)] = np.inf
        cost[parent_node] = np.inf
        return cost

    def symmetry(self, left: np.ndarray, right: np.ndarray) -> np.ndarray:
        """Pairwise cost [L, R] of left candidate nodes against right ones."""
        a, b = self.relative[left], self.relative[right]
        mirrored = a * [-1.0, 1.0]
        depth = (self.graph.nodes[left, 2][:, None] - self.graph.nodes[right, 2][None, :]) / self.frame.scale
        gap = np.sum((mirrored[:, None, :] - b[None, :, :]) ** 2, axis=2) + depth**2
        return WEIGHTS["symmetry"] * gap / 0.05


def _top(cost: np.ndarray, k: int) -> np.ndarray:
    k = min(k, int(np.sum(np.isfinite(cost))))
    idx = np.argpartition(cost, k - 1)[:k] if k < len(cost) else np.arange(len(cost))
    return idx[np.argsort(cost[idx])]


def _leaf_groups(skeleton: Skeleton, kept: list[int]) -> list[list[int]]:
    """Leaves (compressed joints without compressed children), a left/right pair as one group."""
    parents_kept = {skeleton.parents[j] for j in range(len(skeleton.names))}
    leaves = [j for j in kept[1:] if j not in parents_kept]
    groups, seen = [], set()
    for j in leaves:
        if j in seen:
            continue
        m = int(skeleton.mirror[j])
        group = [j] if m == j else sorted([j, m], key=lambda x: skeleton.names[x][-1] != "l")
        seen.update(group)
        groups.append(group)
    return groups


def embed_skeleton(graph: InteriorGraph, skeleton: Skeleton, frame: Frame) -> Embedding:
    """The lowest-penalty embedding of `skeleton` into `graph`; see the module docstring."""
    kept, chains = compressed(skeleton)
    chain_of = {c[-1]: c for c in chains}
    costs = _Costs(graph, skeleton, frame)
    branch = [j for j in kept if j not in {g for grp in _leaf_groups(skeleton, kept) for g in grp}]
    groups = _leaf_groups(skeleton, kept)
    compressed_parent = {c[-1]: skeleton.parents[c[0]] for c in chains}
    best: dict = {"penalty": np.inf, "nodes": None}

    def solve_leaves(nodes: dict[int, int], bound: float) -> tuple[float, dict[int, int]]:
        total, placed = 0.0, {}
        for group in groups:
            vectors = [costs.unary(j) + costs.bone(chain_of[j], nodes[compressed_parent[j]]) for j in group]
            if len(group) == 1:
                node = int(np.argmin(vectors[0]))
                total += float(vectors[0][node])
                placed[group[0]] = node
            else:
                left, right = _top(vectors[0], LEAF_CANDIDATES), _top(vectors[1], LEAF_CANDIDATES)
                pair = vectors[0][left][:, None] + vectors[1][right][None, :] + costs.symmetry(left, right)
                i, k = np.unravel_index(np.argmin(pair), pair.shape)
                total += float(pair[i, k])
                placed[group[0]], placed[group[1]] = int(left[i]), int(right[k])
            if total >= bound:
                return np.inf, {}
        return total, placed

    def search(level: int, nodes: dict[int, int], partial: float) -> None:
        if partial >= best["penalty"]:
            return
        if level == len(branch):
            total, leaves = solve_leaves(nodes, best["penalty"] - partial)
            if partial + total < best["penalty"]:
                best["penalty"], best["nodes"] = partial + total, {**nodes, **leaves}
            return
        joint = branch[level]
        cost = costs.unary(joint)
        if joint in chain_of:
            cost = cost + costs.bone(chain_of[joint], nodes[compressed_parent[joint]])
        for node in _top(cost, BRANCH_CANDIDATES):
            search(level + 1, {**nodes, joint: int(node)}, partial + float(cost[node]))

    search(0, {}, 0.0)
    if best["nodes"] is None or best["penalty"] > MAX_PENALTY:
        raise NotHumanoid(f"no embedding of the {len(skeleton.names)}-joint human skeleton fits this mesh "
                          f"(best penalty {best['penalty']:.1f}, limit {MAX_PENALTY}): is it a standing humanoid, "
                          "Y up and facing +Z (or given with the right axes)?")
    return _decompress(graph, skeleton, costs, chains, best["nodes"], float(best["penalty"]))


def _decompress(graph: InteriorGraph, skeleton: Skeleton, costs: _Costs, chains: list[list[int]],
                nodes: dict[int, int], penalty: float) -> Embedding:
    positions = np.zeros_like(skeleton.positions)
    for j, n in nodes.items():
        positions[j] = graph.nodes[n]
    paths = {}
    for chain in chains:
        start = nodes[skeleton.parents[chain[0]]]
        _, pred = costs.geodesic(start)
        path = [nodes[chain[-1]]]
        while path[-1] != start:
            path.append(int(pred[path[-1]]))
        path = np.asarray(path[::-1])
        paths[chain[-1]] = path
        polyline = graph.nodes[path]
        ref = skeleton.positions[[skeleton.parents[chain[0]]] + chain]
        fractions = np.cumsum(np.linalg.norm(np.diff(ref, axis=0), axis=1))
        fractions /= fractions[-1]
        positions[chain[:-1]] = along(polyline, fractions[:-1])
    return Embedding(positions=positions, nodes=nodes, paths=paths, penalty=penalty)


def along(polyline: np.ndarray, fractions: np.ndarray) -> np.ndarray:
    """Points [K, 3] at arc-length `fractions` [K] (0..1) of a polyline [P, 3]."""
    seg = np.linalg.norm(np.diff(polyline, axis=0), axis=1)
    if len(polyline) < 2 or seg.sum() <= 0:
        return np.repeat(polyline[:1], len(fractions), axis=0)
    cum = np.concatenate([[0.0], np.cumsum(seg)]) / seg.sum()
    return np.stack([np.interp(fractions, cum, polyline[:, c]) for c in range(3)], axis=1)
