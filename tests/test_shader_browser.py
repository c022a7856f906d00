"""The GLSL chunk and probebake-three.js in a real headless Chromium (WebGL2 through SwiftShader),
bound to a real bake's textures from a live service, against POST /sample (the CPU sampler)."""

from __future__ import annotations

import io
import json
import shutil
import zipfile
from dataclasses import replace
from pathlib import Path

import httpx
import numpy as np
import pytest
from conftest import LiveService, wait_for_terminal
from scipy.spatial import Delaunay

from lightprobes.volume import FLAG_VALID, read_volume

pytestmark = pytest.mark.browser

ROOT = Path(__file__).resolve().parent.parent
CHROMIUM = shutil.which("chromium") or "/usr/bin/chromium"
# WebGL2 on a machine without a GPU: ANGLE over SwiftShader (software Vulkan).
CHROMIUM_ARGS = ["--no-sandbox", "--use-angle=swiftshader", "--enable-unsafe-swiftshader", "--disable-quic",
                 "--no-first-run", "--disable-background-networking", "--disable-component-update", "--disable-sync"]
#: Agreement asked of the chunk: 0.1 % of the irradiance's magnitude (float32 on the GPU, float64 on the CPU).
RELATIVE = 1e-3


@pytest.fixture(scope="module")
def baked(tmp_path_factory):
    """A live service holding one finished bake of the Cornell box over scattered probes (a Delaunay
    mesh whose hull is not a box); yields (service url, bake id, the volume)."""
    tmp = tmp_path_factory.mktemp("shader")
    service = LiveService(tmp / "data", {"PROBEBAKE_WORKERS": "1", "PROBEBAKE_TOKENS": ""})
    service.start()
    try:
        src = ROOT / "examples" / "cornell-box"
        archive = io.BytesIO()
        with zipfile.ZipFile(archive, "w") as z:
            for name in ("CornellBox-Original.obj", "CornellBox-Original.mtl"):
                z.write(src / name, name)
        rng = np.random.default_rng(12)
        points = rng.uniform([-0.9, 0.1, -0.9], [0.9, 1.9, 0.9], (40, 3)).round(4).tolist()
        with httpx.Client(base_url=service.url, timeout=60) as http:
            scene = http.post("/v1/scenes", files={"file": ("cornell.zip", archive.getvalue())})
            assert scene.status_code == 201, scene.text
            bake = http.post("/v1/bakes", json={"scene": scene.json()["id"], "layout": {"points": points},
                                                "quality": {"preset": "preview"}})
            assert bake.status_code == 202, bake.text
            bake_id = bake.json()["id"]
            assert wait_for_terminal(http, bake_id, timeout=300.0, poll=0.2)["status"] == "succeeded"
            volume = read_volume(http.get(f"/v1/bakes/{bake_id}/volume").content)
        yield service.url, bake_id, volume
    finally:
        service.stop()


@pytest.fixture(scope="module")
def page(baked):
    playwright = pytest.importorskip("playwright.sync_api")
    with playwright.sync_playwright() as p:
        browser = p.chromium.launch(executable_path=CHROMIUM, args=CHROMIUM_ARGS)
        page = browser.new_page()
        page.set_default_timeout(120_000)
        errors: list[str] = []
        # Failed requests are told by URL (the favicon is the dashboard's, not this page's business).
        page.on("console", lambda m: errors.append(m.text)
                if m.type == "error" and not m.text.startswith("Failed to load resource") else None)
        page.on("pageerror", lambda e: errors.append(str(e)))
        page.on("response", lambda r: errors.append(f"{r.status} {r.url}")
                if r.status >= 400 and not r.url.endswith("/favicon.ico") else None)
        page.goto(baked[0] + "/healthz")
        page.errors = errors
        yield page
        browser.close()


def query_points(volume, count: int, seed: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """float32-exact points, half of them random mixtures of a random tet's probes (inside the hull)
    and half uniform in a box twice the probes' bounds (mostly outside), unit normals, and whether
    each point is inside the hull by Qhull (an independent test)."""
    rng = np.random.default_rng(seed)
    valid = (volume.probe_flags & FLAG_VALID) != 0
    pos = volume.probe_positions[valid].astype(np.float64)
    lo, hi = pos.min(axis=0), pos.max(axis=0)
    centre, half = 0.5 * (lo + hi), (hi - lo)
    tets = volume.tet_vertices[rng.integers(0, volume.tet_count, count // 2)]
    mixed = np.einsum("mk,mkj->mj", rng.dirichlet(np.ones(4), count // 2),
                      volume.probe_positions[tets].astype(np.float64))
    scattered = rng.uniform(centre - half, centre + half, (count - count // 2, 3))
    points = np.concatenate([mixed, scattered]).astype(np.float32)
    normals = rng.normal(size=(count, 3))
    normals = (normals / np.linalg.norm(normals, axis=1, keepdims=True)).astype(np.float32)
    inside = Delaunay(pos).find_simplex(points.astype(np.float64)) >= 0
    return points, normals, inside


def cpu_irradiance(url: str, bake_id: str, points: np.ndarray, normals: np.ndarray) -> np.ndarray:
    body = {"points": points.astype(np.float64).tolist(), "normals": normals.astype(np.float64).tolist()}
    response = httpx.post(f"{url}/v1/bakes/{bake_id}/sample", json=body, timeout=60)
    assert response.status_code == 200, response.text
    return np.asarray(response.json()["irradiance"])


def assert_close(gpu: np.ndarray, cpu: np.ndarray, tolerance: float = RELATIVE) -> None:
    """Per point, the largest channel difference within `tolerance` of the point's largest channel
    (floored at 1e-3 of the median, for the rare near-black point)."""
    scale = np.maximum(np.abs(cpu).max(axis=1), 1e-3 * np.median(np.abs(cpu).max(axis=1)))
    error = np.abs(gpu - cpu).max(axis=1) / scale
    worst = int(np.argmax(error))
    assert error.max() <= tolerance, (f"point {worst}: GPU {gpu[worst]} vs /sample {cpu[worst]} "
                                      f"(relative {error[worst]:.2e}); median relative {np.median(error):.2e}")


# Binds the manifest's textures to the chunk with plain WebGL2 (what any engine does), evaluates
# lpv_irradiance per point in the vertex or the fragment stage, writes it to an RGBA32F target.
EVALUATE_CHUNK = """
async ({bake, points, normals, stage, intensity}) => {
  const base = `/v1/bakes/${bake}`;
  const chunk = await (await fetch(`${base}/shader`)).text();
  const manifest = await (await fetch(`${base}/textures`)).json();
  const canvas = document.createElement('canvas');
  const gl = canvas.getContext('webgl2');
  if (!gl) throw new Error('no WebGL2');
  if (!gl.getExtension('EXT_color_buffer_float')) throw new Error('no EXT_color_buffer_float');
  const GL = {RGBAIntegerFormat: [gl.RGBA_INTEGER, {UnsignedIntType: gl.RGBA32UI}],
              RedIntegerFormat: [gl.RED_INTEGER, {UnsignedIntType: gl.R32UI}],
              RGBAFormat: [gl.RGBA, {FloatType: gl.RGBA32F}], RGFormat: [gl.RG, {FloatType: gl.RG32F}]};
  const TYPES = {UnsignedIntType: [gl.UNSIGNED_INT, Uint32Array], FloatType: [gl.FLOAT, Float32Array]};
  const names = ['lpv_t_mesh_vertices', 'lpv_t_mesh_neighbours', 'lpv_t_mesh_lookup',
                 'lpv_t_probe_positions', 'lpv_t_probe_data', 'lpv_t_probe_depth'];
  gl.pixelStorei(gl.UNPACK_ALIGNMENT, 1);
  const units = {};
  for (const [unit, name] of names.entries()) {
    const e = manifest.textures.find((t) => t.name === name);
    const data = new TYPES[e.type][1](await (await fetch(`${base}/textures/${name}`)).arrayBuffer());
    const [format, internal] = [GL[e.format][0], GL[e.format][1][e.type]];
    const target = name === 'lpv_t_mesh_lookup' ? gl.TEXTURE_3D : gl.TEXTURE_2D;
    gl.activeTexture(gl.TEXTURE0 + unit);
    gl.bindTexture(target, gl.createTexture());
    gl.texParameteri(target, gl.TEXTURE_MIN_FILTER, gl.NEAREST);
    gl.texParameteri(target, gl.TEXTURE_MAG_FILTER, gl.NEAREST);
    if (target === gl.TEXTURE_3D) {
      gl.texImage3D(target, 0, internal, e.width, e.height, e.depth, 0, format, TYPES[e.type][0], data);
    } else {
      gl.texImage2D(target, 0, internal, e.width, e.height, 0, format, TYPES[e.type][0], data);
    }
    units[name] = unit;
  }
  const head = '#version 300 es\\nprecision highp float;\\nprecision highp int;\\n';
  const inVertex = stage === 'vertex';
  const vs = head + (inVertex ? chunk : '') + `
    in vec3 a_point; in vec3 a_normal; in vec2 a_pixel;
    flat out vec3 v_point; flat out vec3 v_normal; flat out vec3 v_value;
    void main() {
      v_point = a_point; v_normal = a_normal;
      v_value = ${inVertex ? 'lpv_irradiance(a_point, a_normal)' : 'vec3(0.0)'};
      gl_Position = vec4(a_pixel, 0.0, 1.0); gl_PointSize = 1.0;
    }`;
  const fs = head + (inVertex ? '' : chunk) + `
    flat in vec3 v_point; flat in vec3 v_normal; flat in vec3 v_value; out vec4 o_value;
    void main() { o_value = vec4(${inVertex ? 'v_value' : 'lpv_irradiance(v_point, v_normal)'}, 1.0); }`;
  const program = gl.createProgram();
  for (const [type, src] of [[gl.VERTEX_SHADER, vs], [gl.FRAGMENT_SHADER, fs]]) {
    const s = gl.createShader(type);
    gl.shaderSource(s, src); gl.compileShader(s);
    if (!gl.getShaderParameter(s, gl.COMPILE_STATUS)) throw new Error('compile: ' + gl.getShaderInfoLog(s));
    gl.attachShader(program, s);
  }
  gl.linkProgram(program);
  if (!gl.getProgramParameter(program, gl.LINK_STATUS)) throw new Error('link: ' + gl.getProgramInfoLog(program));
  gl.useProgram(program);
  for (const [name, unit] of Object.entries(units)) gl.uniform1i(gl.getUniformLocation(program, name), unit);
  gl.uniform1f(gl.getUniformLocation(program, 'lpv_intensity'), intensity);
  const n = points.length / 3, width = 64, height = Math.ceil(n / width);
  const pixel = new Float32Array(2 * n);
  for (let i = 0; i < n; i++) {
    pixel[2 * i] = ((i % width) + 0.5) / width * 2 - 1;
    pixel[2 * i + 1] = (Math.floor(i / width) + 0.5) / height * 2 - 1;
  }
  for (const [name, data, size] of [['a_point', points, 3], ['a_normal', normals, 3], ['a_pixel', pixel, 2]]) {
    const loc = gl.getAttribLocation(program, name);
    gl.bindBuffer(gl.ARRAY_BUFFER, gl.createBuffer());
    gl.bufferData(gl.ARRAY_BUFFER, new Float32Array(data), gl.STATIC_DRAW);
    gl.enableVertexAttribArray(loc);
    gl.vertexAttribPointer(loc, size, gl.FLOAT, false, 0, 0);
  }
  const target = gl.createTexture();
  gl.activeTexture(gl.TEXTURE0 + names.length);  // a unit of its own, not the last texture's
  gl.bindTexture(gl.TEXTURE_2D, target);
  gl.texStorage2D(gl.TEXTURE_2D, 1, gl.RGBA32F, width, height);
  gl.bindFramebuffer(gl.FRAMEBUFFER, gl.createFramebuffer());
  gl.framebufferTexture2D(gl.FRAMEBUFFER, gl.COLOR_ATTACHMENT0, gl.TEXTURE_2D, target, 0);
  if (gl.checkFramebufferStatus(gl.FRAMEBUFFER) !== gl.FRAMEBUFFER_COMPLETE) throw new Error('float target incomplete');
  gl.viewport(0, 0, width, height);
  gl.clearColor(NaN, NaN, NaN, NaN); gl.clear(gl.COLOR_BUFFER_BIT);
  gl.drawArrays(gl.POINTS, 0, n);
  const out = new Float32Array(4 * width * height);
  gl.readPixels(0, 0, width, height, gl.RGBA, gl.FLOAT, out);
  const error = gl.getError();
  if (error !== gl.NO_ERROR) throw new Error('WebGL error ' + error);
  const rgb = [];
  for (let i = 0; i < n; i++) rgb.push([out[4 * i], out[4 * i + 1], out[4 * i + 2]]);
  return rgb;
}
"""


def evaluate_chunk(page, bake_id, points, normals, stage, intensity=1.0) -> np.ndarray:
    values = page.evaluate(EVALUATE_CHUNK, {"bake": bake_id, "points": points.ravel().tolist(),
                                            "normals": normals.ravel().tolist(), "stage": stage,
                                            "intensity": intensity})
    return np.asarray(values, dtype=np.float64)


@pytest.mark.parametrize("stage", ["fragment", "vertex"])
def test_chunk_matches_sample_inside_and_outside_the_hull(baked, page, stage):
    url, bake_id, volume = baked
    points, normals, inside = query_points(volume, 512, seed=3)
    assert 0.1 < inside.mean() < 0.9  # both kinds of point are tested
    gpu = evaluate_chunk(page, bake_id, points, normals, stage)
    cpu = cpu_irradiance(url, bake_id, points, normals)
    assert np.all(np.isfinite(gpu))
    assert_close(gpu[inside], cpu[inside])
    assert_close(gpu[~inside], cpu[~inside])
    assert not page.errors, page.errors


def test_chunk_scales_by_lpv_intensity(baked, page):
    url, bake_id, volume = baked
    points, normals, _ = query_points(volume, 128, seed=4)
    gpu = evaluate_chunk(page, bake_id, points, normals, "fragment", intensity=2.5)
    assert_close(gpu, 2.5 * cpu_irradiance(url, bake_id, points, normals))


# probebake-three.js on a tilted plane seen by an orthographic camera, rendered to float targets:
# world positions (a plain ShaderMaterial), the probe GI alone, the same material under a white
# ambient light of irradiance 1 (three's own indirect diffuse path: GI / ambient = E), a directional
# light with and without GI (it must add), Lambert as well, intensity 2 (a uniform, no recompile)
# and the vertex stage.
RENDER_THREE = """
async ({bake, size}) => {
  const THREE = await import('/static/vendor/three/three.module.js');
  const { loadVolume } = await import('/static/probebake-three.js');
  const volume = await loadVolume(`/v1/bakes/${bake}`);
  const renderer = new THREE.WebGLRenderer({ canvas: document.createElement('canvas') });
  renderer.outputColorSpace = THREE.LinearSRGBColorSpace;
  renderer.toneMapping = THREE.NoToneMapping;
  renderer.setClearColor(0x000000, 0);
  const target = new THREE.WebGLRenderTarget(size, size, { type: THREE.FloatType });
  const camera = new THREE.OrthographicCamera(-0.9, 0.9, 0.9, -0.9, 0.1, 10);
  camera.position.set(0, 3, 0);
  camera.up.set(0, 0, -1);
  camera.lookAt(0, 1, 0);
  const plane = new THREE.PlaneGeometry(1.6, 1.6, 1, 1);
  const mesh = new THREE.Mesh(plane);
  mesh.position.set(0.05, 1.0, -0.05);
  mesh.rotation.set(-Math.PI / 2 + 0.35, 0.25, 0.1);
  const scene = new THREE.Scene();
  scene.add(mesh);
  const render = (material, lights = []) => {
    mesh.material = material;
    lights.forEach((light) => scene.add(light));
    renderer.setRenderTarget(target);
    renderer.render(scene, camera);
    lights.forEach((light) => scene.remove(light));
    const out = new Float32Array(4 * size * size);
    renderer.readRenderTargetPixels(target, 0, 0, size, size, out);
    return Array.from(out);
  };
  const positions = render(new THREE.ShaderMaterial({
    vertexShader: 'varying vec3 w; void main() { w = (modelMatrix * vec4(position, 1.0)).xyz; gl_Position = projectionMatrix * viewMatrix * vec4(w, 1.0); }',
    fragmentShader: 'varying vec3 w; void main() { gl_FragColor = vec4(w, 1.0); }',
  }));
  const standard = () => new THREE.MeshStandardMaterial({ color: 0xffffff, roughness: 1, metalness: 0 });
  const sun = () => { const l = new THREE.DirectionalLight(0xffffff, 2); l.position.set(1, 3, 2); return l; };
  const ambient = () => new THREE.AmbientLight(0xffffff, 1);
  const gi = standard();
  const lighting = volume.transform(gi, { stage: 'fragment', intensity: 1 });
  const out = { positions };
  out.gi = render(gi);
  out.ambient = render(standard(), [ambient()]);
  out.sun = render(standard(), [sun()]);
  out.giSun = render(gi, [sun()]);
  const programs = renderer.info.programs.length;
  lighting.intensity = 2;
  out.gi2 = render(gi);
  out.recompiled = renderer.info.programs.length !== programs;
  lighting.intensity = 1;
  const lambert = new THREE.MeshLambertMaterial({ color: 0xffffff });
  out.ownHookRan = false;
  lambert.onBeforeCompile = () => { out.ownHookRan = true; };  // a host's own hook keeps running
  const lambertLighting = volume.transform(lambert, { stage: 'fragment' });
  out.lambert = render(lambert);
  lambertLighting.dispose();
  out.lambertDisposed = render(lambert);
  out.lambertAmbient = render(new THREE.MeshLambertMaterial({ color: 0xffffff }), [ambient()]);
  lighting.stage = 'vertex';
  out.vertex = render(gi);
  mesh.updateMatrixWorld();
  const p = plane.attributes.position;
  out.corners = [0, 1, 2, 3].map((i) => new THREE.Vector3().fromBufferAttribute(p, i).applyMatrix4(mesh.matrixWorld).toArray());
  out.triangles = Array.from(plane.index.array);
  out.normal = new THREE.Vector3(0, 0, 1).transformDirection(mesh.matrixWorld).toArray();
  const gl = renderer.getContext();
  out.glError = gl.getError();
  return out;
}
"""


def test_three_transform_adds_the_probe_irradiance_as_indirect_diffuse(baked, page):
    url, bake_id, _ = baked
    size = 32
    out = page.evaluate(RENDER_THREE, {"bake": bake_id, "size": size})
    assert out["glError"] == 0 and not page.errors, (out["glError"], page.errors)

    def image(name):
        return np.asarray(out[name], dtype=np.float64).reshape(-1, 4)

    positions = image("positions")
    covered = positions[:, 3] == 1.0
    assert covered.mean() > 0.5
    points = positions[covered, :3]
    normal = np.asarray(out["normal"])
    normals = np.repeat(normal[None], len(points), axis=0)
    irradiance = cpu_irradiance(url, bake_id, points, normals)

    def rgb(name):
        return image(name)[covered, :3]

    # GI / (white ambient of irradiance 1) through the same material is the irradiance E itself.
    assert_close(rgb("gi") / rgb("ambient"), irradiance)
    assert_close(rgb("lambert") / rgb("lambertAmbient"), irradiance)
    assert out["ownHookRan"], "transform dropped the material's own onBeforeCompile"
    assert np.all(rgb("lambertDisposed") == 0.0) and np.all(rgb("lambert") > 0.0)  # dispose removes the GI
    assert_close(rgb("gi2") / rgb("ambient"), 2.0 * irradiance)
    assert not out["recompiled"], "changing intensity recompiled the material"
    # The material's own direct light is untouched: GI and the sun add.
    assert_close(rgb("giSun"), rgb("gi") + rgb("sun"))
    # Per vertex: E at the plane's corners, interpolated linearly over its two triangles.
    corners = np.asarray(out["corners"])
    at_corners = cpu_irradiance(url, bake_id, corners, np.repeat(normal[None], 4, axis=0))
    expected = np.zeros_like(irradiance)
    for tri in np.asarray(out["triangles"]).reshape(-1, 3):
        a, b, c = corners[tri]
        basis = np.linalg.pinv(np.stack([b - a, c - a], axis=1))  # plane coordinates of q − a
        uv = (points - a) @ basis.T
        w = np.column_stack([1.0 - uv.sum(axis=1), uv])
        mine = np.all(w >= -1e-6, axis=1)
        expected[mine] = w[mine] @ at_corners[tri]
    assert_close(rgb("vertex") / rgb("ambient"), expected)


def serve_volume(page, name: str, volume) -> None:
    """Answer the page's requests for /v1/bakes/{name}/(textures|shader) from a volume built here, as
    the service answers them for a bake."""
    from lightprobes.shader import glsl_chunk
    from lightprobes.textures import volume_textures

    textures = volume_textures(volume)
    manifest = {"textures": [t.manifest() for t in textures.values()]}
    chunk = glsl_chunk(volume)

    def answer(route):
        path = route.request.url.split(f"/v1/bakes/{name}", 1)[1]
        if path == "/textures":
            route.fulfill(status=200, content_type="application/json", body=json.dumps(manifest))
        elif path.startswith("/textures/"):
            route.fulfill(status=200, content_type="application/octet-stream", body=textures[path[10:]].data)
        elif path == "/shader":
            route.fulfill(status=200, content_type="text/plain", body=chunk, headers={"ETag": f'"{name}"'})
        else:
            route.fulfill(status=404, body="")

    page.route(f"**/v1/bakes/{name}/**", answer)


def grid_naming_volume():
    """A 4x3x3-probe grid that names its layout grid (so /sample blends on its lattice, with the normal
    bias and extrapolation), three probes invalid, one relocated, one nudged within the lattice's reach
    of moved corners, probes seeing walls at 0.6-3 units."""
    from test_sampler import linear_sh, make_volume

    grid = {"min": [-1.0, 0.0, -1.0], "max": [2.0, 2.0, 1.0], "resolution": [3, 2, 2]}
    lo, hi, res = (np.asarray(grid[k], np.float64) for k in ("min", "max", "resolution"))
    axes = [np.linspace(lo[a], hi[a], int(res[a]) + 1) for a in range(3)]
    z, y, x = np.meshgrid(axes[2], axes[1], axes[0], indexing="ij")
    positions = np.stack([x, y, z], axis=-1).reshape(-1, 3)
    positions[13] += [0.2, -0.1, 0.15]  # relocated: keeps its lattice place, moves for the depth test
    positions[22] += [0.06, -0.05, 0.08]  # nudged off a surface: the lattice reads it where it is
    valid = np.ones(len(positions), bool)
    valid[[5, 17, 30]] = False
    rng = np.random.default_rng(21)
    r = 6
    mean = rng.uniform(0.6, 3.0, (len(positions), r, r))
    depth = np.stack([mean, mean**2 + rng.uniform(0.0, 0.05, mean.shape)], axis=-1)
    sh = linear_sh(positions) * rng.uniform(0.8, 1.2, (len(positions), 9, 3))
    volume = make_volume(positions, sh, depth=depth, valid=valid)
    volume.metadata["layout_grid"] = json.dumps(grid)
    volume.probe_sh[~valid] = 0.0  # as the bake stores invalid probes
    volume.probe_depth[~valid] = 0.0
    return volume


def test_chunk_matches_the_sampler_on_a_volume_that_names_its_grid(page):
    from lightprobes.sampler import DEFAULT_BLEND, Blend, layout_grid, sample

    volume = grid_naming_volume()
    assert layout_grid(volume) is not None
    serve_volume(page, "grid-naming", volume)
    rng = np.random.default_rng(8)
    # the box and a cell beyond it on every side: lattice, extrapolation and clamping
    points = rng.uniform([-2.0, -1.0, -2.0], [3.0, 3.0, 2.0], (512, 3)).astype(np.float32)
    normals = rng.normal(size=(512, 3))
    normals = (normals / np.linalg.norm(normals, axis=1, keepdims=True)).astype(np.float32)
    cpu = sample(volume, points.astype(np.float64), normals.astype(np.float64)).irradiance
    # the lattice path is what is tested: the file's mesh would give other values
    mesh = sample(volume, points.astype(np.float64), normals.astype(np.float64),
                  blend=Blend(depth_filter=DEFAULT_BLEND.depth_filter)).irradiance
    assert np.mean(np.abs(mesh - cpu).max(axis=1) > 0.01 * np.abs(cpu).max(axis=1)) > 0.5
    # and the second tap's limiter acts on some of the points
    unlimited = sample(volume, points.astype(np.float64), normals.astype(np.float64),
                       blend=replace(DEFAULT_BLEND, max_darkening=float("inf"))).irradiance
    assert np.mean(np.abs(unlimited - cpu).max(axis=1) > 0.01 * np.abs(cpu).max(axis=1)) > 0.03
    # and the nudged probe, read where it is (Newton's inverse of its cell's trilinear map), matters
    slots = sample(volume, points.astype(np.float64), normals.astype(np.float64),
                   blend=replace(DEFAULT_BLEND, moved_corners=0.0)).irradiance
    assert np.mean(np.abs(slots - cpu).max(axis=1) > 0.001 * np.abs(cpu).max(axis=1)) > 0.02
    for stage in ("fragment", "vertex"):
        assert_close(evaluate_chunk(page, "grid-naming", points, normals, stage), cpu)


def test_chunk_matches_the_sampler_on_a_refined_grid(page):
    """Cells split in two (docs/refined-lattice.md): the half cells' weights, the grid's value spread
    over a cell's probes, the nudged corners' Newton steps, with the depth test, both taps and two
    invalid probes; and a point at every kind of cell."""
    from test_refined_lattice import GRID_PROBES, PLAIN, refined_volume
    from test_sampler import linear_sh

    from lightprobes.sampler import sample

    volume, _ = refined_volume(sh_of=lambda p: linear_sh(p) * np.random.default_rng(9).uniform(0.8, 1.2, (len(p), 9, 3)))
    rng = np.random.default_rng(10)
    r = volume.depth_resolution
    mean = rng.uniform(0.6, 3.0, (volume.probe_count, r, r))
    volume.probe_depth[:] = np.stack([mean, mean**2 + rng.uniform(0.0, 0.05, mean.shape)], axis=-1)
    invalid = [7, GRID_PROBES + 12]
    volume.probe_flags[invalid] = 0
    volume.probe_sh[invalid] = 0.0
    serve_volume(page, "refined", volume)
    points = rng.uniform([-1.6, -0.6, -1.6], [3.6, 3.6, 2.6], (768, 3)).astype(np.float32)
    normals = rng.normal(size=(768, 3))
    normals = (normals / np.linalg.norm(normals, axis=1, keepdims=True)).astype(np.float32)
    p64, n64 = points.astype(np.float64), normals.astype(np.float64)
    got = sample(volume, p64, n64)
    weights = np.asarray(sample(volume, p64, n64, blend=PLAIN).weights)
    assert np.mean(np.abs(weights[:, 8:]).sum(axis=1) > 0.05) > 0.2  # added probes weigh at many points
    assert np.mean(np.abs(weights[:, 8:]).sum(axis=1) == 0.0) > 0.2  # and cells read on the grid remain
    for stage in ("fragment", "vertex"):
        assert_close(evaluate_chunk(page, "refined", points, normals, stage), got.irradiance)


def test_chunk_reads_the_valid_neighbours_where_an_extrapolation_weighs_only_an_invalid_corner(page):
    from lightprobes.sampler import sample

    volume = grid_naming_volume()
    corner = 0  # the box's (min, min, min) corner, invalid here
    volume.probe_flags[corner] = 0
    volume.probe_sh[corner] = 0.0
    volume.probe_depth[corner] = 0.0
    serve_volume(page, "invalid-corner", volume)
    rng = np.random.default_rng(23)
    # beyond that corner along all three axes (a cell is 1 unit; the default reaches half a cell out),
    # normals pointing away from the box so both taps stay out there
    points = (np.array([-1.0, 0.0, -1.0]) - rng.uniform(0.3, 0.6, (64, 3))).astype(np.float32)
    normals = np.tile(np.float32([-0.577, -0.577, -0.577]), (64, 1))
    got = sample(volume, points.astype(np.float64), normals.astype(np.float64))
    assert np.all(np.asarray(got.weights)[np.asarray(got.probes) == corner] == 0.0)
    assert np.all(got.irradiance.max(axis=1) > 0.0)  # the valid neighbours' light, not the clamp of a negative
    assert_close(evaluate_chunk(page, "invalid-corner", points, normals, "fragment"), got.irradiance)
