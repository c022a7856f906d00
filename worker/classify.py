"""Probe classification: inside geometry, too close to a surface, and relocation (DESIGN §6 "prepare").

Each probe casts the same fixed set of spherical Fibonacci rays. A ray that first meets a face from its
back (dot(direction, face normal) > 0) counts as a back-face hit; a probe whose share of back-face hits
is above `inside_share` is inside geometry, and so is one that hits faces only from behind (outside a
room's shell, e.g. just beyond the edge where its wall meets its floor, most rays leave into the void and
the share stays low). Sidedness of materials is ignored here on purpose: it
shapes light transport, not topology, and OBJ carries none (its loader marks every material double
sided) — the authored winding of closed meshes is outward in every format we load, so the winding is
what tells inside from outside.

Distances are measured against the probe's local spacing (its nearest-neighbour distance in the
layout), so the result does not depend on the scene's units. A probe is *too close* when its nearest
hit is nearer than `clearance` × spacing.

Relocation, for inside and too-close probes, in at most `RELOCATION_ROUNDS` rounds:
- inside: move through the nearest back face to its front side; where the probe's free neighbours
  (layout probes within `NEIGHBOUR_REACH` × spacing that are not inside) lie to one side of it, only
  through a back face on their side (within `EXIT_CONE` of their direction where one is in reach,
  else in the hemisphere towards them): a grid's boundary layer in a floor slab,
  a roof or an outer wall has its free neighbours in the room, and the nearest face would often take
  it out of the building instead (below the ground, onto the sunlit roof); with no such exit within
  reach it stays inside and is invalid;
- too close: move away from the nearest surface seen from its front, along its normal;
in both cases to twice the clearance from that surface (so a re-check does not sit on the threshold),
and only while the total move stays within `max_move` × spacing. A probe that ends outside is flagged
relocated; one that is still inside returns to its layout position and is flagged inside and not valid;
a too-close probe whose move would put it inside stays where it was.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial import cKDTree

from lightprobes.volume import FLAG_INSIDE, FLAG_RELOCATED, FLAG_VALID
from worker.sampling import spherical_fibonacci
from worker.tracer import Tracer

#: Rays per probe: at 128 the back-face share is resolved to under 1%, and the angular gap between rays
#: (about 18°) still finds a wall near a probe at a small fraction of the spacing.
CLASSIFY_RAYS = 128
#: A probe on a wall sees half its rays leave through the back (0.5), inside a box standing on a floor
#: about 0.5 too, inside a closed mesh 1.0; open space with a few flipped faces stays well below 0.25.
INSIDE_SHARE = 0.25
#: Too close: nearer to a surface than this fraction of the local spacing. Such a probe sees that one
#: surface fill half its sphere, and the texels facing it read a depth near 0.
CLEARANCE = 0.05
#: A probe moves at most this fraction of its spacing: beyond it, it would trespass on a neighbour's
#: cell and the tetrahedral mesh would no longer follow the layout.
MAX_MOVE = 0.5
#: A probe in a room corner is near three surfaces; each round moves it off one.
RELOCATION_ROUNDS = 3
#: Bound on rays per embree call, to keep a large layout's memory flat.
MAX_RAYS_PER_CALL = 1 << 18
#: Classification rays start this fraction of the tracer's ray offset behind the probe (see `_trace`).
BACK_OFF = 0.1
#: An inside probe's neighbours are the layout probes within this × its spacing (a grid's 26, the
#: cube diagonal being 1.73).
NEIGHBOUR_REACH = 1.8
#: Its free neighbours lie to one side when their mean offset is at least this × its spacing (a probe
#: in a block amid free air has them all round, a mean near 0, and keeps the nearest exit).
SIDED = 0.25
#: The exit towards that side: the nearest back face hit by a ray within this cosine of it (a 60°
#: cone) that is within reach, else the nearest in the hemisphere towards it (a probe just inside a
#: block's face whose few free neighbours lie round a corner still leaves through that face).
EXIT_CONE = 0.5


@dataclass
class Classification:
    """positions : float64 (N, 3) after relocation (layout order, never reordered)
    flags     : uint8 (N,) FLAG_VALID | FLAG_INSIDE | FLAG_RELOCATED
    spacing   : float64 (N,) the local spacing each probe was judged by
    counts    : valid, inside (found inside before relocation), relocated, invalid (inside and could
                not be moved out), too_close (outside but nearer than the clearance, before relocation)
    rays_traced : rays cast
    """

    positions: np.ndarray
    flags: np.ndarray
    spacing: np.ndarray
    counts: dict[str, int]
    rays_traced: int


@dataclass
class _Probe:
    """One classification pass over n probes (parallel arrays)."""

    inside: np.ndarray  # bool (n,)
    nearest_t: np.ndarray  # float64 (n,) nearest hit of any side, inf if nothing hit
    front_t: np.ndarray  # float64 (n,) nearest front-face hit, inf if none
    front_dir: np.ndarray  # float64 (n, 3)
    front_normal: np.ndarray  # float64 (n, 3) its face's front normal
    back_t: np.ndarray  # float64 (n,), inf if no back-face hit
    back_dir: np.ndarray  # float64 (n, 3)
    back_normal: np.ndarray  # float64 (n, 3)


def local_spacing(positions: np.ndarray, fallback: float) -> np.ndarray:
    """Each probe's distance to its nearest other probe, float64 (N,); `fallback` for a lone probe."""
    positions = np.asarray(positions, dtype=np.float64)
    n = len(positions)
    if n < 2:
        return np.full(n, float(fallback))
    k = min(n, 3)
    dist, _ = cKDTree(positions).query(positions, k=k)
    # a duplicate point has a zero nearest distance: take the next one, else the fallback
    spacing = dist[:, 1]
    if k > 2:
        spacing = np.where(spacing > 0, spacing, dist[:, 2])
    return np.where(spacing > 0, spacing, float(fallback))


def classify_probes(
    tracer: Tracer,
    positions: np.ndarray,
    spacing: np.ndarray | None = None,
    *,
    rays: int = CLASSIFY_RAYS,
    inside_share: float = INSIDE_SHARE,
    clearance: float = CLEARANCE,
    max_move: float = MAX_MOVE,
) -> Classification:
    """Classify, relocate or invalidate probes (see the module docstring for the rules).

    positions : float (N, 3) world positions in layout order.
    spacing   : float (N,) local spacing; default the nearest-neighbour distance in `positions`.
    Raises ValueError naming the argument that is malformed.
    """
    positions = np.ascontiguousarray(positions, dtype=np.float64)
    if positions.ndim != 2 or positions.shape[1] != 3:
        raise ValueError(f"positions: expected shape (N, 3), got {positions.shape}")
    if not np.isfinite(positions).all():
        raise ValueError("positions: non-finite coordinates")
    if spacing is None:
        spacing = local_spacing(positions, fallback=tracer.extent)
    spacing = np.asarray(spacing, dtype=np.float64)
    if spacing.shape != (len(positions),):
        raise ValueError(f"spacing: expected shape ({len(positions)},), got {spacing.shape}")
    if not (np.isfinite(spacing).all() and (spacing > 0).all()):
        raise ValueError("spacing: must be finite and positive")
    if not 0.0 < inside_share < 1.0:
        raise ValueError(f"inside_share: must be in (0, 1), got {inside_share}")
    if rays < 1:
        raise ValueError(f"rays: must be positive, got {rays}")
    start_rays = tracer.rays_traced
    directions = spherical_fibonacci(rays)
    n = len(positions)
    pos = positions.copy()
    clear = clearance * spacing
    max_dist = max_move * spacing
    reach = max_dist - 2.0 * clear  # a face farther along a ray than this cannot be left through in one move

    first = _trace(tracer, pos, directions, inside_share)
    inside0 = first.inside
    toward = _free_side(positions, spacing, inside0)
    sided = np.flatnonzero(np.any(toward != 0.0, axis=1))
    if len(sided):  # their exits again, restricted to the side of their free neighbours
        again = _trace(tracer, pos[sided], directions, inside_share, toward[sided], reach[sided])
        for f in ("back_t", "back_dir", "back_normal"):
            getattr(first, f)[sided] = getattr(again, f)
    too_close0 = ~inside0 & (first.nearest_t < clear)
    state_inside = inside0.copy()
    state_close = too_close0.copy()
    work = np.flatnonzero(inside0 | too_close0)
    work_state = _subset(first, work)
    for _round in range(RELOCATION_ROUNDS):
        if len(work) == 0:
            break
        target = _relocation_target(pos[work], work_state, clear[work])
        fits = np.linalg.norm(target - positions[work], axis=1) <= max_dist[work]
        work, target = work[fits], target[fits]
        pos[work] = target
        work_state = _trace(tracer, pos[work], directions, inside_share, toward[work], reach[work])
        state_inside[work] = work_state.inside
        state_close[work] = ~work_state.inside & (work_state.nearest_t < clear[work])
        keep = state_inside[work] | state_close[work]
        work = work[keep]
        work_state = _subset(work_state, keep)

    # a probe still inside goes back to its layout position; inside from the start means invalid
    ended_inside = state_inside
    pos[ended_inside] = positions[ended_inside]
    invalid = ended_inside & inside0
    moved = np.any(pos != positions, axis=1)
    flags = np.zeros(n, dtype=np.uint8)
    flags[~invalid] |= FLAG_VALID
    flags[invalid] |= FLAG_INSIDE
    flags[moved] |= FLAG_RELOCATED
    counts = {
        "valid": int((~invalid).sum()),
        "inside": int(inside0.sum()),
        "relocated": int(moved.sum()),
        "invalid": int(invalid.sum()),
        "too_close": int(too_close0.sum()),
    }
    return Classification(pos, flags, spacing, counts, tracer.rays_traced - start_rays)


def _free_side(positions: np.ndarray, spacing: np.ndarray, inside: np.ndarray) -> np.ndarray:
    """float64 (N, 3): for each inside probe whose free neighbours lie to one side (module docstring),
    the unit direction of their mean offset; 0 elsewhere."""
    toward = np.zeros_like(positions)
    rows = np.flatnonzero(inside)
    if not len(rows) or inside.all():
        return toward
    tree = cKDTree(positions[~inside])
    free = positions[~inside]
    for i, near in zip(rows, tree.query_ball_point(positions[rows], NEIGHBOUR_REACH * spacing[rows]), strict=True):
        if near:
            offset = free[near].mean(axis=0) - positions[i]
            length = np.linalg.norm(offset)
            if length >= SIDED * spacing[i]:
                toward[i] = offset / length
    return toward


def _trace(tracer: Tracer, pos: np.ndarray, directions: np.ndarray, inside_share: float,
           toward: np.ndarray | None = None, reach: np.ndarray | None = None) -> _Probe:
    """Cast the classification rays of every probe, `MAX_RAYS_PER_CALL` rays at a time. With `toward`
    (n, 3), a probe's back-face exit is looked for only within `EXIT_CONE` of its row (where non-zero)."""
    step = max(1, MAX_RAYS_PER_CALL // len(directions))
    starts = range(0, max(len(pos), 1), step)  # an empty set still gives one (empty) part
    if toward is None:
        toward = np.zeros_like(pos)
    if reach is None:
        reach = np.full(len(pos), np.inf)
    parts = [_trace_chunk(tracer, pos[a : a + step], directions, inside_share, toward[a : a + step],
                          reach[a : a + step]) for a in starts]
    if len(parts) == 1:
        return parts[0]
    names = _Probe.__dataclass_fields__
    return _Probe(*(np.concatenate([getattr(p, f) for p in parts]) for f in names))


def _trace_chunk(tracer: Tracer, pos: np.ndarray, directions: np.ndarray, inside_share: float,
                 toward: np.ndarray, reach: np.ndarray) -> _Probe:
    n, k = len(pos), len(directions)
    d = np.broadcast_to(directions, (n, k, 3)).reshape(-1, 3)
    # start a hair behind the probe so a surface through the probe itself is hit (at t = 0) from both
    # sides, instead of depending on how float32 rounds a ray that starts on the plane; a tenth of the
    # tracer's offset is still 16 float32 steps of the scene's extent
    back_off = BACK_OFF * tracer.epsilon
    origins = np.repeat(pos, k, axis=0) - back_off * d
    hits = tracer.intersect(origins, d)
    t = np.maximum(hits.t - back_off, 0.0).reshape(n, k)
    normal = np.zeros((n * k, 3))
    normal[hits.hit] = tracer.face_normals[hits.prim[hits.hit]]
    normal = normal.reshape(n, k, 3)
    facing = np.einsum("nkj,kj->nk", normal, directions)
    back = np.isfinite(t) & (facing > 0.0)
    t_front = np.where(facing < 0.0, t, np.inf)
    # geometry seen only from behind is a shell seen from outside: a probe beyond a room's edge,
    # where most rays leave into the void, has a back-face share under any threshold
    inside = (back.mean(axis=1) > inside_share) | (back.any(axis=1) & ~np.isfinite(t_front).any(axis=1))

    rows = np.arange(n)
    near_front = np.argmin(t_front, axis=1)
    sided = np.any(toward != 0.0, axis=1)
    cosine = toward @ directions.T
    t_cone = np.where(back & (~sided[:, None] | (cosine >= EXIT_CONE)) & (t <= reach[:, None]), t, np.inf)
    t_half = np.where(back & (~sided[:, None] | (cosine >= 0.0)), t, np.inf)
    t_back = np.where(np.isfinite(t_cone).any(axis=1, keepdims=True), t_cone, t_half)
    near_back = np.argmin(t_back, axis=1)
    # the exit's distance from its face's plane in float64: embree's float32 t would make where a probe
    # lands depend on the scene's scale and on which ray of the cone found the face
    exit_t = t_back[rows, near_back]
    found = np.flatnonzero(np.isfinite(exit_t))
    if len(found):
        prim = hits.prim.reshape(n, k)[found, near_back[found]]
        normal_f, d_f = tracer.face_normals[prim], directions[near_back[found]]
        height = np.einsum("ij,ij->i", tracer.vertices[tracer.faces[prim, 0]] - pos[found], normal_f)
        exit_t[found] = np.maximum(height / np.einsum("ij,ij->i", d_f, normal_f), 0.0)
    return _Probe(
        inside=inside,
        nearest_t=t.min(axis=1),
        front_t=t_front[rows, near_front],
        front_dir=directions[near_front],
        front_normal=normal[rows, near_front],
        back_t=exit_t,
        back_dir=directions[near_back],
        back_normal=normal[rows, near_back],
    )


def _subset(state: _Probe, index: np.ndarray) -> _Probe:
    return _Probe(*(getattr(state, f)[index] for f in _Probe.__dataclass_fields__))


def _relocation_target(pos: np.ndarray, state: _Probe, clear: np.ndarray) -> np.ndarray:
    """Where each probe would go: out through its nearest back face if inside, else off its nearest
    surface; float64 (n, 3). A probe with nothing to move along gets a target it cannot reach (inf)."""
    target = np.full_like(pos, np.inf)
    ins = state.inside & np.isfinite(state.back_t)
    # through the back face: to the hit point, then out along the front normal
    target[ins] = (
        pos[ins]
        + state.back_dir[ins] * state.back_t[ins, None]
        + state.back_normal[ins] * (2.0 * clear[ins, None])
    )
    # off the nearest surface seen from the front: a back face near an outside probe is the far side
    # of an edge or corner it sits on, and moving away from that would move it out of the room
    out = ~state.inside & (state.front_t < clear)
    n = state.front_normal[out]
    height = state.front_t[out] * -np.einsum("ij,ij->i", state.front_dir[out], n)
    target[out] = pos[out] + (2.0 * clear[out] - height)[:, None] * n
    return target
