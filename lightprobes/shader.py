"""The GLSL chunk that does on the GPU what `lightprobes.sampler.sample` does (docs/shader.md).

`glsl_chunk(volume)` returns GLSL ES 3.00 source, also valid desktop GLSL 3.30 (the host writes the
``#version`` line, so the chunk can be pasted or included anywhere after it). It declares the six
samplers named as the textures (`lightprobes.textures.NAMES`) and ``uniform float lpv_intensity``,
inlines everything else the bake fixes, and defines ``vec3 lpv_irradiance(vec3 world_position,
vec3 world_normal)``.

Each GLSL function is the twin of one Python function, with the same name after ``lpv_``; a change to
one must be made to the other (tests/test_shader_browser.py holds them together):

| GLSL                    | Python                                   |
|-------------------------|------------------------------------------|
| lpv_lookup_cell         | lightprobes.lookup.lookup_cell           |
| lpv_barycentric         | tetmesh._Simplicial.barycentric          |
| lpv_closest_in_tet      | tetmesh.closest_in_simplices             |
| lpv_walk                | lightprobes.lookup.walk                  |
| lpv_locate_by_walk      | lightprobes.lookup.locate_by_walk        |
| lpv_cell_weight         | lightprobes.sampler.cell_weights         |
| lpv_cell_map            | lightprobes.sampler._cell_map_jacobian   |
| lpv_lattice_weights     | lightprobes.sampler.lattice_weights      |
| lpv_moved_weights       | lightprobes.sampler.moved_weights        |
| lpv_moved_cell          | lightprobes.sampler._moved_cell_weights  |
| lpv_lattice_node        | lightprobes.textures.lattice_node_texels |
| lpv_refined_weights     | lightprobes.sampler.refined_weights      |
| lpv_probe_texel         | positions, probe_flags & FLAG_VALID (w)  |
| lpv_oct_encode          | lightprobes.octahedral.encode            |
| lpv_fold                | lightprobes.sampler._fold                |
| lpv_depth_moments       | lightprobes.sampler.depth_moments        |
| lpv_visibility          | lightprobes.sampler.visibility           |
| lpv_sh_irradiance       | lightprobes.sh.irradiance_paired         |
| lpv_blend_sh            | lightprobes.sampler._blend_at            |
| lpv_irradiance          | lightprobes.sampler.sample               |
"""

from __future__ import annotations

import hashlib
import math

import numpy as np

from lightprobes.lookup import WALK_STEPS
from lightprobes.sampler import (
    DEFAULT_BLEND,
    MOVED_MIN_VOLUME,
    MOVED_NEWTON_STEPS,
    VARIANCE_FLOOR,
    lattice_nodes,
    layout_grid,
    moved_still,
    volume_spacing,
)
from lightprobes.sh import A_HAT, LUMINANCE, Y00, Y1, Y2_ABS, Y20, Y22
from lightprobes.textures import MAX_WIDTH, PROBE_DATA_TEXELS, PROBES_PER_ROW, lattice_node_texels, row_layout
from lightprobes.volume import Volume

#: Barycentric tolerance of the GPU walk: float32 weights of a point on a shared face come out a few
#: ulps negative; within this the point is inside (weights clamped), as the CPU's 1e-12 is in float64.
GPU_INSIDE_TOLERANCE = 1e-6

#: The names (and GLSL types) of the uniforms the chunk declares, in binding order.
UNIFORMS = (
    ("lpv_t_mesh_vertices", "highp usampler2D"),
    ("lpv_t_mesh_neighbours", "highp usampler2D"),
    ("lpv_t_mesh_lookup", "highp usampler3D"),
    ("lpv_t_probe_positions", "highp sampler2D"),
    ("lpv_t_probe_data", "highp sampler2D"),
    ("lpv_t_probe_depth", "highp sampler2D"),
    ("lpv_intensity", "float"),
)


class ShaderError(ValueError):
    """The volume cannot be evaluated by the chunk (e.g. it has no tetrahedra)."""


def _f(x: float) -> str:
    """A GLSL float literal that rounds to the same float32 as x."""
    value = float(np.float32(x))
    if not math.isfinite(value):
        raise ShaderError(f"constant {x!r} is not finite in float32")
    text = repr(value)
    return text if ("." in text or "e" in text) else text + ".0"


def _vec3(v) -> str:
    return "vec3(" + ", ".join(_f(c) for c in v) + ")"


def chunk_constants(volume: Volume) -> dict[str, str]:
    """The bake's constants as GLSL literals, by name (what `glsl_chunk` inlines)."""
    if volume.tet_count == 0:
        dim = volume.metadata.get("mesh_dimension", "?")
        raise ShaderError(f"tet_vertices: the volume has no tetrahedra (mesh_dimension {dim}); the chunk "
                          "walks a 3D mesh, so sample such a volume on the CPU")
    lmin = np.asarray(volume.lookup_min, dtype=np.float64)
    lmax = np.asarray(volume.lookup_max, dtype=np.float64)
    dz, dy, dx = volume.lookup.shape
    size = np.where(lmax > lmin, lmax - lmin, 1.0)  # as lookup.lookup_cell
    pos = np.asarray(volume.probe_positions, dtype=np.float64)
    extent = float(np.ptp(pos, axis=0).max()) if len(pos) > 1 else 1.0  # as sampler.visibility
    r = volume.depth_resolution
    # as sampler.sample with DEFAULT_BLEND: the lattice and the second tap where the volume names its
    # grid (a volume that names none goes through its mesh with one tap)
    grid = layout_grid(volume) if DEFAULT_BLEND.lattice else None
    bias = DEFAULT_BLEND.normal_bias
    two_taps = bias > 0 and (grid is not None or not DEFAULT_BLEND.lattice)
    glo, ghi, gres = grid if grid is not None else (np.zeros(3), np.ones(3), np.ones(3, np.int64))
    return {
        "lpv_lookup_min": _vec3(lmin),
        "lpv_lookup_max": _vec3(lmax),
        "lpv_lookup_size": _vec3(size),
        "lpv_lookup_dims": f"ivec3({dx}, {dy}, {dz})",
        "lpv_mesh_width": str(row_layout(volume.tet_count)[0]),
        "lpv_probe_width": str(row_layout(volume.probe_count + len(lattice_node_texels(volume)))[0]),
        "lpv_probe_count": str(volume.probe_count),
        "lpv_probe_data_texels": str(PROBE_DATA_TEXELS),
        "lpv_probes_per_row": str(PROBES_PER_ROW),
        "lpv_depth_resolution": str(r),
        "lpv_depth_tiles_per_row": str(MAX_WIDTH // r),
        "lpv_variance_floor": _f(VARIANCE_FLOOR * max(extent, 1e-300) ** 2),
        "lpv_use_depth": "true" if np.asarray(volume.probe_depth).size else "false",
        "lpv_walk_steps": str(WALK_STEPS),
        "lpv_inside_tolerance": _f(GPU_INSIDE_TOLERANCE),
        "lpv_normal_bias": _f(bias * volume_spacing(volume)) if bias else "0.0",
        "lpv_has_grid": "true" if grid is not None else "false",
        "lpv_refined": "true" if grid is not None and lattice_nodes(volume) is not None else "false",
        "lpv_grid_min": _vec3(glo),
        "lpv_grid_size": _vec3(ghi - glo),
        "lpv_grid_res": f"ivec3({int(gres[0])}, {int(gres[1])}, {int(gres[2])})",
        "lpv_grid_reach": _f(DEFAULT_BLEND.extrapolate),
        # the reach in scene units: `moved_corners` × the grid cell's largest edge
        "lpv_moved_reach": _f(DEFAULT_BLEND.moved_corners * float(np.max((ghi - glo) / gres)) if grid is not None else 0.0),
        "lpv_moved_min_volume": _f(MOVED_MIN_VOLUME),
        # a node closer than this to its slot has not moved (sampler.refined_weights)
        "lpv_moved_still": _f(moved_still((ghi - glo) / gres, pos)),
        "lpv_moved_newton_steps": str(MOVED_NEWTON_STEPS),
        "lpv_normal_extrapolate": _f(DEFAULT_BLEND.normal_extrapolate if two_taps else 0.0),
        # below 0: no limit (`Blend`'s inf, which a GLSL literal cannot spell)
        "lpv_max_darkening": _f(DEFAULT_BLEND.max_darkening if math.isfinite(DEFAULT_BLEND.max_darkening) else -1.0),
        "lpv_luminance": _vec3(LUMINANCE),
        "lpv_directional_gain": _f(DEFAULT_BLEND.directional_gain),
    }


_CONST_TYPES = {
    "lpv_lookup_min": "vec3", "lpv_lookup_max": "vec3", "lpv_lookup_size": "vec3", "lpv_lookup_dims": "ivec3",
    "lpv_mesh_width": "int", "lpv_probe_width": "int", "lpv_probe_data_texels": "int",
    "lpv_probes_per_row": "int", "lpv_depth_resolution": "int", "lpv_depth_tiles_per_row": "int",
    "lpv_variance_floor": "float", "lpv_use_depth": "bool", "lpv_walk_steps": "int",
    "lpv_inside_tolerance": "float", "lpv_normal_bias": "float", "lpv_has_grid": "bool", "lpv_refined": "bool",
    "lpv_probe_count": "int",
    "lpv_grid_min": "vec3", "lpv_grid_size": "vec3", "lpv_grid_res": "ivec3", "lpv_grid_reach": "float",
    "lpv_moved_reach": "float", "lpv_moved_min_volume": "float", "lpv_moved_still": "float", "lpv_moved_newton_steps": "int",
    "lpv_normal_extrapolate": "float", "lpv_max_darkening": "float", "lpv_luminance": "vec3",
    "lpv_directional_gain": "float",
}


def _sh_constants() -> dict[str, str]:
    """Â_l · K_lm of each basis term (DESIGN §2; Ramamoorthi & Hanrahan 2001, 'An efficient
    representation for irradiance environment maps', eq. 13), from lightprobes.sh's exact values."""
    return {
        "LPV_C0": _f(A_HAT[0] * Y00),
        "LPV_C1": _f(A_HAT[1] * Y1),
        "LPV_C2": _f(A_HAT[4] * Y2_ABS),
        "LPV_C3": _f(A_HAT[6] * Y20),
        "LPV_C4": _f(A_HAT[8] * Y22),
    }


_BODY = """\
// The walk (lpv_walk) takes at most lpv_walk_steps = {walk_steps} steps: {walk_steps} tet texel pairs at worst.

struct lpv_Location {{
    int tet;       // the tet whose probes the weights apply to
    vec4 weights;  // barycentric, >= 0, summing to 1
}};

ivec2 lpv_mesh_texel(int tet) {{
    return ivec2(tet % lpv_mesh_width, tet / lpv_mesh_width);
}}

vec3 lpv_probe_position(int probe) {{
    return texelFetch(lpv_t_probe_positions, ivec2(probe % lpv_probe_width, probe / lpv_probe_width), 0).xyz;
}}

// Seed tet: the lookup cell holding p, clamped to the grid (lookup.lookup_cell).
int lpv_lookup_cell(vec3 p) {{
    ivec3 cell = clamp(ivec3(floor((p - lpv_lookup_min) / lpv_lookup_size * vec3(lpv_lookup_dims))),
                       ivec3(0), lpv_lookup_dims - 1);
    return int(texelFetch(lpv_t_mesh_lookup, cell, 0).r);
}}

// Barycentric weights of p in the tet (a, b, c, d), by ratios of triple products.
vec4 lpv_barycentric(vec3 p, vec3 a, vec3 b, vec3 c, vec3 d) {{
    vec3 e1 = b - a, e2 = c - a, e3 = d - a, q = p - a;
    float volume = dot(e1, cross(e2, e3));
    vec3 lam = vec3(dot(q, cross(e2, e3)), dot(e1, cross(q, e3)), dot(e1, cross(e2, q))) / volume;
    return vec4(1.0 - lam.x - lam.y - lam.z, lam);
}}

// Nearest point of triangle (a, b, c) to p as weights over (a, b, c), by Voronoi regions
// (Ericson, Real-Time Collision Detection, 5.1.5).
vec3 lpv_closest_on_triangle(vec3 p, vec3 a, vec3 b, vec3 c) {{
    vec3 ab = b - a, ac = c - a, ap = p - a;
    float d1 = dot(ab, ap), d2 = dot(ac, ap);
    if (d1 <= 0.0 && d2 <= 0.0) return vec3(1.0, 0.0, 0.0);
    vec3 bp = p - b;
    float d3 = dot(ab, bp), d4 = dot(ac, bp);
    if (d3 >= 0.0 && d4 <= d3) return vec3(0.0, 1.0, 0.0);
    float vc = d1 * d4 - d3 * d2;
    if (vc <= 0.0 && d1 >= 0.0 && d3 <= 0.0) {{
        float v = d1 / (d1 - d3);
        return vec3(1.0 - v, v, 0.0);
    }}
    vec3 cp = p - c;
    float d5 = dot(ab, cp), d6 = dot(ac, cp);
    if (d6 >= 0.0 && d5 <= d6) return vec3(0.0, 0.0, 1.0);
    float vb = d5 * d2 - d1 * d6;
    if (vb <= 0.0 && d2 >= 0.0 && d6 <= 0.0) {{
        float w = d2 / (d2 - d6);
        return vec3(1.0 - w, 0.0, w);
    }}
    float va = d3 * d6 - d5 * d4;
    if (va <= 0.0 && (d4 - d3) >= 0.0 && (d5 - d6) >= 0.0) {{
        float w = (d4 - d3) / ((d4 - d3) + (d5 - d6));
        return vec3(0.0, 1.0 - w, w);
    }}
    float denom = 1.0 / (va + vb + vc);
    float v = vb * denom, w = vc * denom;
    return vec3(1.0 - v - w, v, w);
}}

float lpv_distance2(vec3 p, vec3 q) {{
    vec3 d = p - q;
    return dot(d, d);
}}

// Weights of the point of tet (a, b, c, d) nearest p: its own weights inside, else the nearest of
// its four faces (tetmesh.closest_in_simplices).
vec4 lpv_closest_in_tet(vec3 p, vec3 a, vec3 b, vec3 c, vec3 d, vec4 weights) {{
    if (all(greaterThanEqual(weights, vec4(0.0)))) return weights;
    vec3 f0 = lpv_closest_on_triangle(p, b, c, d);  // the face opposite vertex 0, and so on
    vec3 f1 = lpv_closest_on_triangle(p, a, c, d);
    vec3 f2 = lpv_closest_on_triangle(p, a, b, d);
    vec3 f3 = lpv_closest_on_triangle(p, a, b, c);
    vec4 best = vec4(0.0, f0);
    float best2 = lpv_distance2(p, f0.x * b + f0.y * c + f0.z * d);
    float d2 = lpv_distance2(p, f1.x * a + f1.y * c + f1.z * d);
    if (d2 < best2) {{ best = vec4(f1.x, 0.0, f1.y, f1.z); best2 = d2; }}
    d2 = lpv_distance2(p, f2.x * a + f2.y * b + f2.z * d);
    if (d2 < best2) {{ best = vec4(f2.x, f2.y, 0.0, f2.z); best2 = d2; }}
    d2 = lpv_distance2(p, f3.x * a + f3.y * b + f3.z * c);
    if (d2 < best2) {{ best = vec4(f3.xyz, 0.0); }}
    return best;
}}

// The visibility walk from the lookup seed: cross the face opposite the most negative weight until
// none is negative (inside), the face is on the hull (outside), or lpv_walk_steps run out; in the
// last two cases the weights of the last tet's point nearest p (lookup.walk).
lpv_Location lpv_walk(vec3 p) {{
    int tet = lpv_lookup_cell(p);
    for (int i = 0; i < lpv_walk_steps; ++i) {{
        uvec4 v = texelFetch(lpv_t_mesh_vertices, lpv_mesh_texel(tet), 0);
        vec4 w = lpv_barycentric(p, lpv_probe_position(int(v.x)), lpv_probe_position(int(v.y)),
                                 lpv_probe_position(int(v.z)), lpv_probe_position(int(v.w)));
        int k = 0;
        float worst = w.x;
        if (w.y < worst) {{ k = 1; worst = w.y; }}
        if (w.z < worst) {{ k = 2; worst = w.z; }}
        if (w.w < worst) {{ k = 3; worst = w.w; }}
        if (worst >= -lpv_inside_tolerance) {{
            w = max(w, 0.0);
            return lpv_Location(tet, w / (w.x + w.y + w.z + w.w));
        }}
        uvec4 n = texelFetch(lpv_t_mesh_neighbours, lpv_mesh_texel(tet), 0);
        uint next = k == 0 ? n.x : k == 1 ? n.y : k == 2 ? n.z : n.w;
        if (next == 0xFFFFFFFFu) break;  // left through a hull face: p is outside
        tet = int(next);
    }}
    uvec4 v = texelFetch(lpv_t_mesh_vertices, lpv_mesh_texel(tet), 0);
    vec3 a = lpv_probe_position(int(v.x)), b = lpv_probe_position(int(v.y));
    vec3 c = lpv_probe_position(int(v.z)), d = lpv_probe_position(int(v.w));
    vec4 w = max(lpv_closest_in_tet(p, a, b, c, d, lpv_barycentric(p, a, b, c, d)), 0.0);
    return lpv_Location(tet, w / (w.x + w.y + w.z + w.w));
}}

// p clamped into the lookup bounds, then walked (lookup.locate_by_walk, docs/interpolation.md 4).
lpv_Location lpv_locate_by_walk(vec3 p) {{
    return lpv_walk(clamp(p, lpv_lookup_min, lpv_lookup_max));
}}

// A probe's texel of lpv_t_probe_positions: its position, and in w 1 where it is valid, else 0.
vec4 lpv_probe_texel(int probe) {{
    return texelFetch(lpv_t_probe_positions, ivec2(probe % lpv_probe_width, probe / lpv_probe_width), 0);
}}

int lpv_grid_index(ivec3 c) {{
    return c.x + (lpv_grid_res.x + 1) * (c.y + (lpv_grid_res.y + 1) * c.z);
}}

// Weight of a cell's corner (0 or 1 an axis) at cell coordinates f: trilinear inside the cell, carried
// on linearly beyond it from the cell's nearest point (sampler.cell_weights).
float lpv_cell_weight(ivec3 corner, vec3 f) {{
    vec3 c = clamp(f, 0.0, 1.0);
    vec3 d = f - c;
    vec3 g = mix(1.0 - c, c, vec3(corner));
    vec3 s = 2.0 * vec3(corner) - 1.0;
    return g.x * g.y * g.z + d.x * s.x * g.y * g.z + d.y * g.x * s.y * g.z + d.z * g.x * g.y * s.z;
}}

// The map f -> sum_k lpv_cell_weight(corner k, f) x[k] of a cell with corners x, and its Jacobian
// d x / d f (sampler._cell_map_jacobian).
vec3 lpv_cell_map(const in vec3 x[8], vec3 f, out mat3 jacobian) {{
    vec3 c = clamp(f, 0.0, 1.0);
    vec3 d = f - c;
    vec3 inside = vec3(equal(d, vec3(0.0)));
    vec3 point = vec3(0.0);
    jacobian = mat3(0.0);
    for (int k = 0; k < 8; ++k) {{
        ivec3 corner = ivec3(k & 1, (k >> 1) & 1, k >> 2);
        vec3 g = mix(1.0 - c, c, vec3(corner));
        vec3 s = 2.0 * vec3(corner) - 1.0;
        vec3 grad = vec3(s.x * g.y * g.z, g.x * s.y * g.z, g.x * g.y * s.z);
        point += (g.x * g.y * g.z + dot(d, grad)) * x[k];  // lpv_cell_weight, from the factors at hand
        // along an axis where f is inside the cell, the extrapolation along the others also moves
        grad += inside * s * vec3(d.y * s.y * g.z + d.z * g.y * s.z, d.x * s.x * g.z + d.z * g.x * s.z,
                                  d.x * s.x * g.y + d.y * g.x * s.y);
        jacobian[0] += grad.x * x[k];
        jacobian[1] += grad.y * x[k];
        jacobian[2] += grad.z * x[k];
    }}
    return point;
}}

// Probes and weights of p over the eight corners of its cell of the layout grid (docs/interpolation.md
// 5): trilinear, p clamped to the box, or up to lpv_grid_reach cells beyond it, which extrapolates
// linearly; corner k is (k & 1, (k >> 1) & 1, k >> 2) of the cell, f p's coordinates in it
// (sampler.lattice_weights).
void lpv_lattice_weights(vec3 p, out int probes[8], out float weights[8], out vec3 f) {{
    vec3 res = vec3(lpv_grid_res);
    vec3 t = clamp((p - lpv_grid_min) / lpv_grid_size * res, vec3(-lpv_grid_reach), res + lpv_grid_reach);
    vec3 cell = clamp(floor(t), vec3(0.0), res - 1.0);
    f = t - cell;
    ivec3 v = ivec3(cell);
    for (int k = 0; k < 8; ++k) {{
        ivec3 corner = ivec3(k & 1, (k >> 1) & 1, k >> 2);
        probes[k] = lpv_grid_index(v + corner);
        weights[k] = lpv_cell_weight(corner, f);
    }}
}}

// A grid probe's (i, j, k) on the grid.
ivec3 lpv_grid_coords(int probe) {{
    int nx = lpv_grid_res.x + 1, ny = lpv_grid_res.y + 1;
    return ivec3(probe % nx, (probe / nx) % ny, probe / (nx * ny));
}}

// World position of a grid probe's slot (its layout position).
vec3 lpv_grid_slot(int probe) {{
    return lpv_grid_min + vec3(lpv_grid_coords(probe)) * lpv_grid_size / vec3(lpv_grid_res);
}}

// The weights w of the point origin + f size in the cell whose slots are origin + corner size and whose
// corners sit at x: its map inverted by lpv_moved_newton_steps Newton steps; w is kept where the
// moved cell's Jacobian there is under lpv_moved_min_volume of the slot cell's volume
// (sampler._moved_cell_weights).
void lpv_moved_cell(vec3 origin, vec3 size, const in vec3 x[8], vec3 f, inout float w[8]) {{
    float min_det = lpv_moved_min_volume * size.x * size.y * size.z;
    vec3 target = origin + f * size;
    vec3 g = f;
    mat3 jacobian;
    for (int i = 0; i < lpv_moved_newton_steps; ++i) {{
        vec3 residual = lpv_cell_map(x, g, jacobian) - target;
        if (determinant(jacobian) >= min_det) g -= inverse(jacobian) * residual;
    }}
    lpv_cell_map(x, g, jacobian);
    if (determinant(jacobian) >= min_det) {{
        for (int k = 0; k < 8; ++k) w[k] = lpv_cell_weight(ivec3(k & 1, (k >> 1) & 1, k >> 2), g);
    }}
}}

// The lattice cell's corners within lpv_moved_reach of their slots taken where they are: the weights
// of the clamped point (f in the slot cell) in the cell they span, its map inverted
// by lpv_moved_newton_steps Newton steps, unless the moved cell's Jacobian there is under
// lpv_moved_min_volume of the slot cell's volume (sampler.moved_weights).
void lpv_moved_weights(const in int probes[8], const in vec4 texels[8], vec3 f, inout float w[8]) {{
    vec3 x[8];
    bool moved = false;
    for (int k = 0; k < 8; ++k) {{
        vec3 slot = lpv_grid_slot(probes[k]);
        x[k] = distance(texels[k].xyz, slot) <= lpv_moved_reach ? texels[k].xyz : slot;
        moved = moved || x[k] != slot;
    }}
    if (!moved) return;  // the slot cell itself: its weights are w already, no Newton steps to spend
    lpv_moved_cell(lpv_grid_slot(probes[0]), lpv_grid_size / vec3(lpv_grid_res), x, f, w);
}}

// The probe at node v of a refined grid's fine lattice, from the texels of lpv_t_probe_positions past
// the probes, four nodes a texel: -1 where the node is the grid's trilinear value, -2 at such a node
// that is the centre of a cell read on the fine lattice (textures.lattice_node_texels).
int lpv_lattice_node(ivec3 v) {{
    int n = v.x + (2 * lpv_grid_res.x + 1) * (v.y + (2 * lpv_grid_res.y + 1) * v.z);
    int texel = lpv_probe_count + n / 4;
    vec4 t = texelFetch(lpv_t_probe_positions, ivec2(texel % lpv_probe_width, texel / lpv_probe_width), 0);
    return int(t[n % 4]);
}}

// A cell of a refined grid read on its fine lattice (docs/refined-lattice.md): the cell_weights of the
// point's half cell (f the point's coordinates in the cell), whose corners are grid probes, added
// probes or the grid's trilinear value, the last spread over the cell's eight probes by their
// trilinear weights there. w: the cell's probes' weights (replaced); added[k], wa[k], ta[k]: half-cell
// corner k's added probe (-1 where none), its weight (0 where none) and its position texel. Corners
// within lpv_moved_reach of their slots are taken where they are, a node that is the grid's value
// where the cell's corners put it (sampler.refined_weights).
void lpv_refined_weights(const in int probes[8], const in vec4 texels[8], vec3 f, inout float w[8],
                         out int added[8], out float wa[8], out vec4 ta[8]) {{
    vec3 size = lpv_grid_size / vec3(lpv_grid_res);
    vec3 tf = 2.0 * f;
    vec3 sub = clamp(floor(tf), vec3(0.0), vec3(1.0));
    vec3 ff = tf - sub;
    ivec3 base = 2 * lpv_grid_coords(probes[0]) + ivec3(sub);
    vec3 cx[8];  // the cell's corners where they are read
    bool cell_moved = false;
    for (int k = 0; k < 8; ++k) {{
        vec3 slot = lpv_grid_slot(probes[k]);
        cx[k] = distance(texels[k].xyz, slot) <= lpv_moved_reach ? texels[k].xyz : slot;
        cell_moved = cell_moved || cx[k] != slot;
    }}
    vec3 x[8];
    float fw[8];
    bool moved = false;
    for (int j = 0; j < 8; ++j) {{
        ivec3 corner = ivec3(j & 1, (j >> 1) & 1, j >> 2);
        ivec3 node = base + corner;
        vec3 slot = lpv_grid_min + vec3(node) * (0.5 * size);
        bool grid_probe = node.x % 2 == 0 && node.y % 2 == 0 && node.z % 2 == 0;
        added[j] = grid_probe ? -1 : max(lpv_lattice_node(node), -1);
        if (added[j] >= 0) {{
            ta[j] = lpv_probe_texel(added[j]);
            x[j] = distance(ta[j].xyz, slot) <= lpv_moved_reach ? ta[j].xyz : slot;
        }} else {{
            ta[j] = vec4(0.0);
            x[j] = slot;
            if (cell_moved) {{
                vec3 u = 0.5 * (sub + vec3(corner));
                x[j] = vec3(0.0);
                for (int k = 0; k < 8; ++k) x[j] += lpv_cell_weight(ivec3(k & 1, (k >> 1) & 1, k >> 2), u) * cx[k];
            }}
        }}
        moved = moved || distance(x[j], slot) > lpv_moved_still;
        fw[j] = lpv_cell_weight(corner, ff);
    }}
    if (moved) lpv_moved_cell(lpv_grid_min + vec3(base) * (0.5 * size), 0.5 * size, x, ff, fw);
    for (int k = 0; k < 8; ++k) w[k] = 0.0;
    for (int j = 0; j < 8; ++j) {{
        wa[j] = added[j] >= 0 ? fw[j] : 0.0;
        if (added[j] >= 0) continue;
        vec3 u = 0.5 * (sub + vec3(j & 1, (j >> 1) & 1, j >> 2));
        for (int k = 0; k < 8; ++k) w[k] += fw[j] * lpv_cell_weight(ivec3(k & 1, (k >> 1) & 1, k >> 2), u);
    }}
}}

// Octahedral coordinates p in [-1, 1]^2 of direction d, y up (docs/volume-format.md 5).
vec2 lpv_oct_encode(vec3 d) {{
    vec2 p = d.xz / (abs(d.x) + abs(d.y) + abs(d.z));
    if (d.y < 0.0) {{
        vec2 s = vec2(p.x >= 0.0 ? 1.0 : -1.0, p.y >= 0.0 ? 1.0 : -1.0);
        p = (1.0 - abs(p.yx)) * s;
    }}
    return p;
}}

// A texel one step beyond the tile folded back in: the octahedral map's edges are mirrored about
// their midpoints, texel (-1, v) is (0, R-1-v) (sampler._fold).
ivec2 lpv_fold(ivec2 t, int r) {{
    bool u_out = t.x < 0 || t.x >= r;
    bool v_out = t.y < 0 || t.y >= r;
    int u = u_out ? clamp(t.x, 0, r - 1) : (v_out ? r - 1 - t.x : t.x);
    int v = v_out ? clamp(t.y, 0, r - 1) : (u_out ? r - 1 - t.y : t.y);
    return ivec2(u, v);
}}

// Depth moments (mean, mean^2) of a probe towards d, bilinear over its tile with folded edges
// (sampler.depth_moments, "bilinear").
vec2 lpv_depth_moments(int probe, vec3 d) {{
    int r = lpv_depth_resolution;
    ivec2 tile = r * ivec2(probe % lpv_depth_tiles_per_row, probe / lpv_depth_tiles_per_row);
    vec2 t = (lpv_oct_encode(d) + 1.0) * (0.5 * float(r)) - 0.5;
    vec2 t0 = floor(t);
    vec2 f = t - t0;
    ivec2 i0 = ivec2(t0);
    vec2 m00 = texelFetch(lpv_t_probe_depth, tile + lpv_fold(i0, r), 0).rg;
    vec2 m10 = texelFetch(lpv_t_probe_depth, tile + lpv_fold(i0 + ivec2(1, 0), r), 0).rg;
    vec2 m01 = texelFetch(lpv_t_probe_depth, tile + lpv_fold(i0 + ivec2(0, 1), r), 0).rg;
    vec2 m11 = texelFetch(lpv_t_probe_depth, tile + lpv_fold(i0 + ivec2(1, 1), r), 0).rg;
    return mix(mix(m00, m10, f.x), mix(m01, m11, f.x), f.y);
}}

// Chebyshev visibility of p from a probe through its filtered depth moments towards p, as DDGI
// (Majercik et al. 2019, 'Dynamic Diffuse Global Illumination with Ray-Traced Irradiance Fields')
// (sampler.visibility).
float lpv_visibility(int probe, vec3 position, vec3 p) {{
    vec3 delta = p - position;
    float r = length(delta);
    if (r == 0.0) return 1.0;  // a point at the probe sees it
    vec2 moments = lpv_depth_moments(probe, delta);
    if (r <= moments.x) return 1.0;
    float variance = max(moments.y - moments.x * moments.x, lpv_variance_floor);
    float excess = r - moments.x;
    return variance / (variance + excess * excess);
}}

vec3 lpv_probe_sh(int probe, int coefficient) {{
    ivec2 texel = ivec2(lpv_probe_data_texels * (probe % lpv_probes_per_row) + coefficient,
                        probe / lpv_probes_per_row);
    return texelFetch(lpv_t_probe_data, texel, 0).rgb;
}}

// E(n) = sum_i A_l(i) c_i Y_i(n) with meep's L2 basis (DESIGN 2); Ramamoorthi & Hanrahan 2001,
// 'An efficient representation for irradiance environment maps' (sh.irradiance_paired).
vec3 lpv_sh_irradiance(const in vec3 c[9], vec3 n) {{
    return {C0} * c[0]
         + {C1} * (-c[1] * n.y + c[2] * n.z - c[3] * n.x)
         + {C2} * (c[4] * n.x * n.y - c[5] * n.y * n.z - c[7] * n.x * n.z)
         + {C3} * c[6] * (3.0 * n.z * n.z - 1.0)
         + {C4} * c[8] * (n.x * n.x - n.y * n.y);
}}

// The blended radiance SH at the biased point q: weights from the grid's lattice (eight probes) or the
// walk (four), shaped by visibility and renormalised, the probes' SH blended (sampler._blend_at).
void lpv_blend_sh(vec3 q, out vec3 c[9]) {{
    int probes[16];
    float w[16];
    float valid[16];
    vec4 texels[16];  // each probe's position texel, read once: its position and, in w, its validity
    int count = 8;
    if (lpv_has_grid) {{
        int cell[8];
        float cw[8];
        vec4 ct[8];
        vec3 f;
        lpv_lattice_weights(q, cell, cw, f);
        for (int k = 0; k < 8; ++k) ct[k] = lpv_probe_texel(cell[k]);
        int added[8];
        float wa[8];
        vec4 ta[8];
        bool fine = lpv_refined && lpv_lattice_node(2 * lpv_grid_coords(cell[0]) + 1) != -1;
        if (fine) {{  // the half cell's weights replace the cell's, moved or not
            lpv_refined_weights(cell, ct, f, cw, added, wa, ta);
            count = 16;
        }} else if (lpv_moved_reach > 0.0) {{
            lpv_moved_weights(cell, ct, f, cw);
        }}
        for (int k = 0; k < 8; ++k) {{
            probes[k] = cell[k];
            w[k] = cw[k];
            texels[k] = ct[k];
            bool some = fine && added[k] >= 0;
            probes[8 + k] = some ? added[k] : cell[0];
            w[8 + k] = some ? wa[k] : 0.0;
            texels[8 + k] = some ? ta[k] : vec4(0.0);
        }}
        for (int k = 0; k < 16; ++k) valid[k] = texels[k].w;
    }} else {{
        lpv_Location loc = lpv_locate_by_walk(q);
        ivec4 tet = ivec4(texelFetch(lpv_t_mesh_vertices, lpv_mesh_texel(loc.tet), 0));
        count = 4;
        for (int k = 0; k < 4; ++k) {{
            probes[k] = tet[k];
            w[k] = loc.weights[k];
            valid[k] = 1.0;
            texels[k] = lpv_probe_texel(probes[k]);
        }}
        for (int k = 4; k < 16; ++k) {{  // unused: every array is written before it is read
            probes[k] = tet.x;
            w[k] = 0.0;
            valid[k] = 0.0;
            texels[k] = vec4(0.0);
        }}
    }}
    // The positive weights are scaled by their shaping and renormalised to what the negative ones (an
    // extrapolation's far layer) leave.
    float negative[16];
    float positive[16];
    float negative_sum = 0.0, total = 0.0;
    for (int k = 0; k < count; ++k) {{
        float wv = w[k] * valid[k];
        float shaping = lpv_use_depth && wv > 0.0 ? lpv_visibility(probes[k], texels[k].xyz, q) : 1.0;
        negative[k] = min(wv, 0.0);
        positive[k] = max(wv, 0.0) * shaping;
        negative_sum += negative[k];
        total += positive[k];
    }}
    if (total > 0.0) {{
        for (int k = 0; k < count; ++k) w[k] = negative[k] + positive[k] * ((1.0 - negative_sum) / total);
    }} else {{
        // no positive weight left: the valid probes' plain weights, their positive parts or else their
        // sizes, renormalised (an invalid probe never gets weight; no valid probe, no light)
        float plain = 0.0, size = 0.0;
        for (int k = 0; k < count; ++k) {{
            plain += max(w[k] * valid[k], 0.0);
            size += abs(w[k] * valid[k]);
        }}
        for (int k = 0; k < count; ++k) {{
            float wv = w[k] * valid[k];
            w[k] = plain > 0.0 ? max(wv, 0.0) / plain : (size > 0.0 ? abs(wv) / size : 0.0);
        }}
    }}
    for (int i = 0; i < 9; ++i) c[i] = vec3(0.0);
    for (int k = 0; k < count; ++k) {{
        if (w[k] == 0.0) continue;
        for (int i = 0; i < 9; ++i) c[i] += w[k] * lpv_probe_sh(probes[k], i);
    }}
}}

// Irradiance (linear RGB, W/m^2) at a world position for a world normal (any length), as
// sampler.sample with its DEFAULT_BLEND: the point biased along the normal (lpv_normal_bias), the SH
// blended there, bands 1 and 2 times lpv_directional_gain, and, with lpv_normal_extrapolate = a > 0,
// also at twice the bias and extrapolated back towards the surface, c(q) + a (c(q) - c(q2)), the step
// scaled down where it would take more than lpv_max_darkening of c(q)'s luminance at n (a limiter:
// a line through taps either side of a shadow's edge overshoots; below 0, none); evaluated for n, times
// lpv_intensity, at least 0.
vec3 lpv_irradiance(vec3 world_position, vec3 world_normal) {{
    vec3 n = normalize(world_normal);
    vec3 c[9];
    lpv_blend_sh(world_position + lpv_normal_bias * n, c);
    for (int i = 1; i < 9; ++i) c[i] *= lpv_directional_gain;
    if (lpv_normal_extrapolate > 0.0) {{
        vec3 delta[9];
        lpv_blend_sh(world_position + 2.0 * lpv_normal_bias * n, delta);
        for (int i = 1; i < 9; ++i) delta[i] *= lpv_directional_gain;
        for (int i = 0; i < 9; ++i) delta[i] = lpv_normal_extrapolate * (c[i] - delta[i]);
        float allowed = lpv_max_darkening * max(dot(lpv_luminance, lpv_sh_irradiance(c, n)), 0.0);
        float d = dot(lpv_luminance, lpv_sh_irradiance(delta, n));
        float s = (lpv_max_darkening >= 0.0 && d < -allowed) ? allowed / -d : 1.0;
        for (int i = 0; i < 9; ++i) c[i] += s * delta[i];
    }}
    return max(lpv_intensity * lpv_sh_irradiance(c, n), vec3(0.0));  // L2 rings: no negative light
}}
"""


def glsl_chunk(volume: Volume, source: str = "") -> str:
    """The GLSL chunk for a volume (module docstring). `source` names it in the header comment (e.g.
    the bake id). Deterministic: the same volume gives the same text. Raises ShaderError for a volume
    the chunk cannot evaluate (no tetrahedra)."""
    constants = chunk_constants(volume)
    sh = _sh_constants()
    lines = [
        "// probebake light probe volume: GLSL ES 3.00 / GLSL 3.30 chunk (docs/shader.md).",
        "// Put it after your #version line (and, in ES, a default float precision); bind the six textures",
        "// of GET /v1/bakes/{id}/textures to the samplers of the same names, set lpv_intensity (1 = as baked),",
        "// and call lpv_irradiance(world_position, world_normal).",
    ]
    if source:
        lines.append(f"// volume: {source}")
    lines.append(f"// probes {volume.probe_count}, tets {volume.tet_count}, depth {volume.depth_resolution}x"
                 f"{volume.depth_resolution}, lookup {'x'.join(str(d) for d in volume.lookup.shape[::-1])}")
    lines.append("")
    lines += [f"uniform {glsl_type} {name};" for name, glsl_type in UNIFORMS]
    lines.append("")
    lines += [f"const {_CONST_TYPES[name]} {name} = {value};" for name, value in constants.items()]
    lines.append("")
    body = _BODY.format(walk_steps=WALK_STEPS, **{k.removeprefix("LPV_"): v for k, v in sh.items()})
    return "\n".join(lines) + "\n" + body


def chunk_etag(text: str) -> str:
    """Strong ETag of a chunk's text: its sha256 in quotes."""
    return '"' + hashlib.sha256(text.encode()).hexdigest() + '"'
