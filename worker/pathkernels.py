"""Compiled per-vertex kernels of the wavefront path tracer (numba), between the embree calls.

The integrator keeps the wavefront in Python — one embree call per bounce for closest hits and one
for shadow rays — and hands each step's per-ray work to these loops, which would otherwise be dozens
of numpy passes over every live path. The estimator is the one described in `worker.integrator`;
random numbers are the same counter-based hash as `worker.sampling.hash_uniforms`.

Rays leave here as float32 in the tracer's centred frame (`Tracer.shift` subtracted), ready for embree.
"""

from __future__ import annotations

import numpy as np
from numba import njit

from lightprobes.sh import Y00, Y1, Y2_ABS, Y20, Y22
from worker.sampling import (
    cosine_hemisphere,
    discrete_remapped,
    frame_to_world,
    lattice_point,
    triangle_barycentrics,
    uniform_cone,
    uniforms_into,
)

_INV_PI = 1.0 / np.pi


@njit(cache=True, error_model="numpy")
def shade_vertices(
    ray, point, shade_n, geo_n, face, albedo, beta, ray_key, ray_counter, stream, apply_rr,
    em_face, em_radiance, em_area, em_normal, em_double, em_v0, em_e1, em_e2, em_cdf, em_pmf,
    pl_pos, pl_int, pl_axis, pl_cos_inner, pl_cos_outer, pl_range,
    dl_dir, dl_irr, dl_cos_half,
    shift, eps, shorten,
    s_o, s_d, s_t, s_c, s_ray, c_o, c_d, c_beta, c_pdf, c_ray,
):  # fmt: skip
    """Next-event estimation and continuation at k live path vertices (albedo (k, 3) per vertex).

    Writes shadow rays (origin, direction, tmax in the tracer frame; contribution (3,) added to
    radiance[s_ray] when unoccluded) and the surviving continuation rays (direction both float32 and
    float64 via c_d, throughput c_beta, bsdf pdf c_pdf). Returns (shadow count, continuation count).
    """
    k = ray.shape[0]
    n_em = em_face.shape[0]
    # Uniforms: continuation 0-1, roulette 2, emitter 3-4, sun cone 5-6 (hashed only with a sun).
    u = np.empty(7 if dl_dir.shape[0] > 0 else 5)
    ns = 0
    nc = 0
    for i in range(k):
        r = ray[i]
        uniforms_into(ray_key[r], ray_counter[r], stream, u)
        f = face[i]
        px, py, pz = point[i, 0], point[i, 1], point[i, 2]
        nx, ny, nz = shade_n[i, 0], shade_n[i, 1], shade_n[i, 2]
        gx, gy, gz = geo_n[i, 0], geo_n[i, 1], geo_n[i, 2]
        # Shadow rays leave on the shading side: the geometric normal flipped to it.
        side = 1.0 if gx * nx + gy * ny + gz * nz > 0 else -1.0
        ox = px + side * eps * gx - shift[0]
        oy = py + side * eps * gy - shift[1]
        oz = pz + side * eps * gz - shift[2]
        fb0 = beta[i, 0] * albedo[i, 0] * _INV_PI
        fb1 = beta[i, 1] * albedo[i, 1] * _INV_PI
        fb2 = beta[i, 2] * albedo[i, 2] * _INV_PI

        # Next-event estimation: point and spot lights.
        for li in range(pl_pos.shape[0]):
            tx, ty, tz = pl_pos[li, 0] - px, pl_pos[li, 1] - py, pl_pos[li, 2] - pz
            dist = np.sqrt(tx * tx + ty * ty + tz * tz)
            if dist <= 0:
                continue
            wx, wy, wz = tx / dist, ty / dist, tz / dist
            cos_s = wx * nx + wy * ny + wz * nz
            if cos_s <= 0:
                continue
            scale = 1.0
            if pl_cos_outer[li] > -1.5:
                cd = -(wx * pl_axis[li, 0] + wy * pl_axis[li, 1] + wz * pl_axis[li, 2])
                x = (cd - pl_cos_outer[li]) / max(1e-3, pl_cos_inner[li] - pl_cos_outer[li])
                x = min(max(x, 0.0), 1.0)
                scale = x * x
            if np.isfinite(pl_range[li]):
                x = min(max(1.0 - (dist / pl_range[li]) ** 4, 0.0), 1.0)
                scale *= x * x
            g = scale * cos_s / (dist * dist)
            if g <= 0:
                continue
            s_o[ns, 0], s_o[ns, 1], s_o[ns, 2] = ox, oy, oz
            s_d[ns, 0], s_d[ns, 1], s_d[ns, 2] = wx, wy, wz
            s_t[ns] = max(dist - shorten, 0.0)
            s_c[ns, 0] = fb0 * pl_int[li, 0] * g
            s_c[ns, 1] = fb1 * pl_int[li, 1] * g
            s_c[ns, 2] = fb2 * pl_int[li, 2] * g
            s_ray[ns] = r
            ns += 1

        # Next-event estimation: directional lights and suns (a disc sampled as a cone).
        for si in range(dl_dir.shape[0]):
            wx, wy, wz = dl_dir[si, 0], dl_dir[si, 1], dl_dir[si, 2]
            ch = dl_cos_half[si]
            if ch < 1.0:
                lx, ly, lz = uniform_cone(u[5], u[6], ch)
                wx, wy, wz = frame_to_world(lx, ly, lz, wx, wy, wz)
            cos_s = wx * nx + wy * ny + wz * nz
            if cos_s <= 0:
                continue
            s_o[ns, 0], s_o[ns, 1], s_o[ns, 2] = ox, oy, oz
            s_d[ns, 0], s_d[ns, 1], s_d[ns, 2] = wx, wy, wz
            s_t[ns] = 3.0e38  # "unbounded", still finite in float32 for embree
            s_c[ns, 0] = fb0 * dl_irr[si, 0] * cos_s
            s_c[ns, 1] = fb1 * dl_irr[si, 1] * cos_s
            s_c[ns, 2] = fb2 * dl_irr[si, 2] * cos_s
            s_ray[ns] = r
            ns += 1

        # Next-event estimation: one emissive triangle by power, balance-weighted against the bsdf.
        if n_em > 0:
            j, ua = discrete_remapped(em_cdf, u[3])
            b1, b2 = triangle_barycentrics(ua, u[4])
            yx = em_v0[j, 0] + b1 * em_e1[j, 0] + b2 * em_e2[j, 0]
            yy = em_v0[j, 1] + b1 * em_e1[j, 1] + b2 * em_e2[j, 1]
            yz = em_v0[j, 2] + b1 * em_e1[j, 2] + b2 * em_e2[j, 2]
            tx, ty, tz = yx - px, yy - py, yz - pz
            d2 = tx * tx + ty * ty + tz * tz
            dist = np.sqrt(d2)
            if dist > 0 and em_face[j] != f:
                wx, wy, wz = tx / dist, ty / dist, tz / dist
                cos_s = wx * nx + wy * ny + wz * nz
                cos_l = -(wx * em_normal[j, 0] + wy * em_normal[j, 1] + wz * em_normal[j, 2])
                if cos_s > 0 and (cos_l > 0 or (em_double[j] and cos_l != 0)):
                    p_light = em_pmf[j] * d2 / (em_area[j] * abs(cos_l))
                    w = cos_s / (p_light + cos_s * _INV_PI)
                    s_o[ns, 0], s_o[ns, 1], s_o[ns, 2] = ox, oy, oz
                    s_d[ns, 0], s_d[ns, 1], s_d[ns, 2] = wx, wy, wz
                    s_t[ns] = max(dist - shorten, 0.0)
                    s_c[ns, 0] = fb0 * em_radiance[j, 0] * w
                    s_c[ns, 1] = fb1 * em_radiance[j, 1] * w
                    s_c[ns, 2] = fb2 * em_radiance[j, 2] * w
                    s_ray[ns] = r
                    ns += 1

        # Continue the path: cosine-weighted direction about the shading normal.
        lx, ly, lz = cosine_hemisphere(u[0], u[1])
        if lz <= 0:
            continue
        wx, wy, wz = frame_to_world(lx, ly, lz, nx, ny, nz)
        b0 = beta[i, 0] * albedo[i, 0]
        b1 = beta[i, 1] * albedo[i, 1]
        b2 = beta[i, 2] * albedo[i, 2]
        top = max(b0, max(b1, b2))
        if top <= 0:
            continue
        # Possibly terminate the path with Russian roulette (survivors reweighted: unbiased).
        if apply_rr and top < 1.0:
            if u[2] >= top:
                continue
            b0, b1, b2 = b0 / top, b1 / top, b2 / top
        c_o[nc, 0], c_o[nc, 1], c_o[nc, 2] = ox, oy, oz
        c_d[nc, 0], c_d[nc, 1], c_d[nc, 2] = wx, wy, wz
        c_beta[nc, 0], c_beta[nc, 1], c_beta[nc, 2] = b0, b1, b2
        c_pdf[nc] = lz * _INV_PI
        c_ray[nc] = r
        nc += 1
    return ns, nc


@njit(cache=True, error_model="numpy")
def add_unoccluded(radiance, s_ray, s_c, occluded):
    """radiance[s_ray] += s_c where not occluded (repeated rays add up)."""
    for i in range(s_ray.shape[0]):
        if not occluded[i]:
            r = s_ray[i]
            radiance[r, 0] += s_c[i, 0]
            radiance[r, 1] += s_c[i, 1]
            radiance[r, 2] += s_c[i, 2]


@njit(cache=True, error_model="numpy")
def gather_hits(
    c_ray, c_d, c_beta, c_pdf, prim, tfar, hu, hv, first,
    face_normals, face_double, face_emissive, face_emission, em_of_face, em_area, em_pmf,
    probe_pmf, ray_row, n_pdf, m, v0, e1, e2, radiance,
    n_ray, n_point, n_shade, n_geo, n_face, n_beta, miss,
):  # fmt: skip
    """Closest hits of the continuation (or camera) rays: emission found, MIS-weighted — against the
    probe's light samples for camera rays (`first`), against the vertex's emitter NEE otherwise —, and
    the next vertices of paths that go on. Returns (next vertex count, miss count)."""
    k = c_ray.shape[0]
    nl = 0
    nm = 0
    for i in range(k):
        f = prim[i]
        r = c_ray[i]
        if f < 0:
            miss[nm] = i
            nm += 1
            continue
        dx, dy, dz = c_d[i, 0], c_d[i, 1], c_d[i, 2]
        gx, gy, gz = face_normals[f, 0], face_normals[f, 1], face_normals[f, 2]
        cos_in = -(gx * dx + gy * dy + gz * dz)
        if not (cos_in > 0 or face_double[f]):
            continue  # a single-sided surface's back: black
        if face_emissive[f]:
            j = em_of_face[f]
            t = np.float64(tfar[i])
            if first:
                weight = 1.0
                if m > 0:
                    p_light = probe_pmf[ray_row[r], j] * t * t / (em_area[j] * abs(cos_in))
                    n_p = n_pdf[r] if n_pdf.shape[0] > 1 else n_pdf[0]  # one a ray where guided
                    weight = n_p / (n_p + m * p_light)
            else:
                p_light = em_pmf[j] * t * t / (em_area[j] * abs(cos_in))
                weight = c_pdf[i] / (c_pdf[i] + p_light)
            radiance[r, 0] += c_beta[i, 0] * face_emission[f, 0] * weight
            radiance[r, 1] += c_beta[i, 1] * face_emission[f, 1] * weight
            radiance[r, 2] += c_beta[i, 2] * face_emission[f, 2] * weight
        a, b = np.float64(hu[i]), np.float64(hv[i])
        s = 1.0 if cos_in > 0 else -1.0
        for c in range(3):
            n_point[nl, c] = v0[f, c] + a * e1[f, c] + b * e2[f, c]
            n_beta[nl, c] = c_beta[i, c]
        n_shade[nl, 0], n_shade[nl, 1], n_shade[nl, 2] = s * gx, s * gy, s * gz
        n_geo[nl, 0], n_geo[nl, 1], n_geo[nl, 2] = gx, gy, gz
        n_face[nl] = f
        n_ray[nl] = r
        nl += 1
    return nl, nm


@njit(cache=True, error_model="numpy")
def probe_light_rays(
    positions, group_probe, group_row, shifts, m, probe_cdf, probe_pmf, em_radiance, em_area, em_normal, em_double,
    em_v0, em_e1, em_e2, n_pdf, shift, shorten, s_o, s_d, s_t, s_index, value, dirs, mp_light,
):  # fmt: skip
    """The probe's light samples: m per (probe, round) group q, on a randomised Fibonacci lattice
    (point k = (k/m, frac(kφ)) + shifts[q], as `sampling.lattice_uniforms` without permutation); the
    first coordinate picks the emitter from the probe's table and, remapped, the point on it.

    Fills dirs (q·m, 3), value (q·m, 3) = Le / (n p_dir + m p_light) and mp_light (q·m,) = m p_light for
    valid samples (0 for the rest), and the shadow rays of the valid ones (s_index: their sample index).
    Returns their count.
    """
    q = group_probe.shape[0]
    n_em = probe_cdf.shape[1]
    ns = 0
    for g in range(q):
        b = group_probe[g]
        row = group_row[g]
        total = probe_cdf[row, n_em - 1] if n_em > 0 else 0.0
        px, py, pz = positions[b, 0], positions[b, 1], positions[b, 2]
        for k in range(m):
            i = g * m + k
            dirs[i, 0], dirs[i, 1], dirs[i, 2] = 0.0, 0.0, 1.0
            value[i, 0], value[i, 1], value[i, 2] = 0.0, 0.0, 0.0
            mp_light[i] = 0.0
            if total <= 0:
                continue
            u0, u1 = lattice_point(k, m, shifts[g, 0], shifts[g, 1])
            j, ua = discrete_remapped(probe_cdf[row], u0)
            b1, b2 = triangle_barycentrics(ua, u1)
            tx = em_v0[j, 0] + b1 * em_e1[j, 0] + b2 * em_e2[j, 0] - px
            ty = em_v0[j, 1] + b1 * em_e1[j, 1] + b2 * em_e2[j, 1] - py
            tz = em_v0[j, 2] + b1 * em_e1[j, 2] + b2 * em_e2[j, 2] - pz
            d2 = tx * tx + ty * ty + tz * tz
            dist = np.sqrt(d2)
            if dist <= 0:
                continue
            wx, wy, wz = tx / dist, ty / dist, tz / dist
            cos_l = -(wx * em_normal[j, 0] + wy * em_normal[j, 1] + wz * em_normal[j, 2])
            if not (cos_l > 0 or (em_double[j] and cos_l != 0)):
                continue
            p_light = probe_pmf[row, j] * d2 / (em_area[j] * abs(cos_l))
            if not p_light > 0:
                continue
            dirs[i, 0], dirs[i, 1], dirs[i, 2] = wx, wy, wz
            mp_light[i] = m * p_light
            inv = 1.0 / (n_pdf + m * p_light)
            value[i, 0] = em_radiance[j, 0] * inv
            value[i, 1] = em_radiance[j, 1] * inv
            value[i, 2] = em_radiance[j, 2] * inv
            s_o[ns, 0], s_o[ns, 1], s_o[ns, 2] = px - shift[0], py - shift[1], pz - shift[2]
            s_d[ns, 0], s_d[ns, 1], s_d[ns, 2] = wx, wy, wz
            s_t[ns] = max(dist - shorten, 0.0)
            s_index[ns] = i
            ns += 1
    return ns


@njit(cache=True, error_model="numpy")
def project_groups(dirs, values, q, n):
    """Σ over each group of n consecutive samples of Y_i(dir) · value: (q·n, 3) × (q·n, 3) → (q, 9, 3),
    the SH basis of `lightprobes.sh` (DESIGN §2) evaluated inline."""
    out = np.zeros((q, 9, 3))
    y = np.empty(9)
    for g in range(q):
        for k in range(n):
            i = g * n + k
            v0, v1, v2 = values[i, 0], values[i, 1], values[i, 2]
            if v0 == 0.0 and v1 == 0.0 and v2 == 0.0:
                continue
            x, yy, z = dirs[i, 0], dirs[i, 1], dirs[i, 2]
            y[0] = Y00
            y[1] = -Y1 * yy
            y[2] = Y1 * z
            y[3] = -Y1 * x
            y[4] = Y2_ABS * x * yy
            y[5] = -Y2_ABS * yy * z
            y[6] = Y20 * (3.0 * z * z - 1.0)
            y[7] = -Y2_ABS * x * z
            y[8] = Y22 * (x * x - yy * yy)
            for c in range(9):
                out[g, c, 0] += y[c] * v0
                out[g, c, 1] += y[c] * v1
                out[g, c, 2] += y[c] * v2
    return out
