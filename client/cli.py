"""The `probebake` command (DESIGN §8): serve, bake, demo, inspect, sample, worker.

Exit codes: 0 done, 1 the service or the bake failed (its problem's title and detail are printed),
2 bad input (one line naming the argument and what is wrong), 130 interrupted (the bake is cancelled
on the service first).
"""

from __future__ import annotations

import argparse
import json
import math
import os
import re
import sys
import time
from collections.abc import Iterator, Sequence
from contextlib import contextmanager
from pathlib import Path
from typing import Any, NoReturn

from ._base import MANIFEST_NAME
from ._client import Client
from ._errors import ProbebakeError, ProblemError

PRESETS = ("preview", "draft", "production", "reference", "interior")
EXIT_FAILED = 1
EXIT_USAGE = 2
EXIT_INTERRUPTED = 130
# Seconds the CLI waits, after Ctrl-C, for the service to confirm the bake stopped.
CANCEL_WAIT = 30.0
# Measured: about 8 s warm on 2 cores (1331 probes at meep's 4096 rays), plus the tracer's one-time
# compilation in a fresh environment.
DEMO_GRID = (10, 10, 10)
DEMO_PRESET = "production"


class UsageError(Exception):
    """Bad input, reported as `probebake <command>: <argument>: <reason>` with exit code 2."""

    def __init__(self, argument: str, reason: str):
        super().__init__(f"{argument}: {reason}")


class _Parser(argparse.ArgumentParser):
    def error(self, message: str) -> NoReturn:
        # argparse prints usage and the message on two lines; one line is easier to read and to grep.
        self.exit(EXIT_USAGE, f"{self.prog}: {message} (see --help)\n")


# Options whose value may start with "-" (a negative coordinate), which argparse takes for an option.
_DASHED_VALUES = ("--grid",)


def _join_dashed_values(argv: Sequence[str]) -> list[str]:
    out: list[str] = []
    for token in argv:
        if out and out[-1] in _DASHED_VALUES and re.match(r"-[\d.]", token):
            out[-1] = f"{out[-1]}={token}"
        else:
            out.append(token)
    return out


def _grid_over(bounds, spacing: float) -> dict:
    """A grid of `spacing` over the scene's bounds. An axis the scene is flat along (a lone floor) gets
    one spacing of height above it (+ along the axis), so the probes have room to sit off the surface."""
    lo, hi = list(bounds.min), list(bounds.max)
    for axis in range(3):
        if hi[axis] - lo[axis] <= 1e-9 * max(spacing, 1.0):
            hi[axis] = lo[axis] + spacing
            print(f"note: the scene is flat along {'xyz'[axis]}; the grid extends {spacing:g} beyond it",
                  file=sys.stderr)
    return {"min": lo, "max": hi, "spacing": spacing}


def main(argv: Sequence[str] | None = None) -> int:
    parser = _build_parser()
    args = parser.parse_args(_join_dashed_values(sys.argv[1:] if argv is None else argv))
    try:
        code = int(args.run(args) or 0)
        sys.stdout.flush()  # inside the try: a closed pipe often shows only at this last flush
        return code
    except UsageError as exc:
        print(f"{args.prog_name}: {exc}", file=sys.stderr)
        return EXIT_USAGE
    except KeyboardInterrupt:
        print(f"{args.prog_name}: interrupted", file=sys.stderr)
        return EXIT_INTERRUPTED
    except BrokenPipeError:
        # A reader such as `head` closed the pipe: stop quietly, as Unix tools do, and keep Python from
        # reporting the same error again when it flushes stdout at exit.
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        return 0
    except ProblemError as exc:
        print(f"{args.prog_name}: {exc.title}: {exc.detail}", file=sys.stderr)
        return EXIT_FAILED
    except ProbebakeError as exc:
        print(f"{args.prog_name}: {exc}", file=sys.stderr)
        return EXIT_FAILED


# ---- arguments -----------------------------------------------------------------------------------


def _floats(text: str, count: int, what: str) -> list[float]:
    parts = text.split(",")
    if len(parts) != count:
        raise argparse.ArgumentTypeError(f"expected {count} comma-separated {what}, got {text!r}")
    try:
        values = [float(p) for p in parts]
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected numbers, got {text!r}") from None
    if not all(math.isfinite(v) for v in values):
        raise argparse.ArgumentTypeError(f"numbers must be finite, got {text!r}")
    return values


def grid_arg(text: str) -> dict[str, Any]:
    """MINX,MINY,MINZ:MAXX,MAXY,MAXZ:NX,NY,NZ -> {"min", "max", "resolution"}."""
    parts = text.split(":")
    if len(parts) != 3:
        raise argparse.ArgumentTypeError(f"expected MINX,MINY,MINZ:MAXX,MAXY,MAXZ:NX,NY,NZ, got {text!r}")
    low, high = _floats(parts[0], 3, "numbers for the minimum"), _floats(parts[1], 3, "numbers for the maximum")
    try:
        resolution = [int(p) for p in parts[2].split(",")]
    except ValueError:
        raise argparse.ArgumentTypeError(f"resolution must be three integers, got {parts[2]!r}") from None
    if len(resolution) != 3 or min(resolution) < 1:
        raise argparse.ArgumentTypeError(f"resolution must be three integers >= 1, got {parts[2]!r}")
    if any(h <= lo for lo, h in zip(low, high, strict=True)):
        raise argparse.ArgumentTypeError(f"maximum must exceed minimum on every axis, got {text!r}")
    return {"min": low, "max": high, "resolution": resolution}


def _number(kind: type, name: str, allow_zero: bool = False):
    """An argparse type: a finite `kind` above zero (or at least zero with `allow_zero`)."""

    def parse(text: str):
        try:
            value = kind(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected {name}, got {text!r}") from None
        if not math.isfinite(value) or value < 0 or (value == 0 and not allow_zero):
            raise argparse.ArgumentTypeError(f"must be {'>= 0' if allow_zero else 'positive'}, got {text!r}")
        return value

    return parse


def _finite(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number, got {text!r}") from None
    if not math.isfinite(value):
        raise argparse.ArgumentTypeError(f"must be finite, got {text!r}")
    return value


def _build_parser() -> argparse.ArgumentParser:
    parser = _Parser(prog="probebake", description="Bake light probe volumes (diffuse GI) and use them.")
    commands = parser.add_subparsers(dest="command", required=True, metavar="COMMAND", parser_class=_Parser)

    serve = commands.add_parser("serve", help="run the HTTP service")
    serve.add_argument("--host", default="127.0.0.1")
    serve.add_argument("--port", type=_number(int, "a port number"), default=8000)
    serve.add_argument("--data-dir", type=Path, default=Path(".probebake"))
    serve.add_argument("--workers", type=_number(int, "an integer"), default=None,
                       help="bake worker processes (default: one per core)")
    serve.set_defaults(run=_serve)

    bake = commands.add_parser("bake", help="bake a scene into a .lpv volume")
    bake.add_argument("scene", metavar="SCENE", type=Path, help="glb, gltf, obj (+mtl), ply, or a zip")
    bake.add_argument("--settings", type=Path, help="JSON file: sky, sun, lights, material overrides")
    where = bake.add_mutually_exclusive_group(required=True)
    where.add_argument("--grid", type=grid_arg, metavar="MINX,MINY,MINZ:MAXX,MAXY,MAXZ:NX,NY,NZ")
    where.add_argument("--spacing", type=_number(float, "a number"), metavar="S",
                       help="a grid with this spacing over the scene's bounds")
    where.add_argument("--points", type=Path, metavar="points.json", help="JSON list of [x, y, z]")
    where.add_argument("--auto", action="store_true",
                       help="place probes automatically where the scene has geometry (docs/placement.md)")
    bake.add_argument("--max-probes", type=_number(int, "an integer"), metavar="N",
                      help="with --auto: the budget of placed probes (default 4096)")
    bake.add_argument("--placement-error", type=_number(float, "a number"), metavar="E",
                      help="with --auto: also place probes where the volume's surface light misses the traced "
                           "light, until this estimated relative error or the budget (docs/placement.md)")
    bake.add_argument("--preset", choices=PRESETS)
    bake.add_argument("--rays", type=_number(int, "an integer"), help="rays per probe")
    bake.add_argument("--bounces", type=_number(int, "an integer", allow_zero=True), help="maximum bounces")
    bake.add_argument("--target-error", type=_number(float, "a number"), metavar="E")
    bake.add_argument("--seed", type=_number(int, "an integer", allow_zero=True))
    bake.add_argument("--estimator", choices=("path", "cache"),
                      help="path (default) or cache: a surface irradiance cache built once for the bake "
                           "(docs/estimators.md)")
    bake.add_argument("--base", metavar="BK_ID",
                      help="with --url: a finished bake of an earlier version of the scene; probes the edit "
                           "cannot reach keep its results, the rest are traced (docs/incremental.md)")
    bake.add_argument("--url", help="a running service (default: start one in this process)")
    bake.add_argument("--token", help="bearer token for --url")
    bake.add_argument("--workers", type=_number(int, "an integer"), default=None,
                      help="worker processes of the in-process service")
    bake.add_argument("-o", "--output", type=Path, required=True, metavar="out.lpv")
    bake.add_argument("--textures", type=Path, metavar="DIR",
                      help="also write the GPU textures (<name>.bin) and their manifest.json to DIR")
    bake.add_argument("--quiet", action="store_true", help="no progress output")
    bake.set_defaults(run=_bake)

    demo = commands.add_parser("demo", help="bake the bundled Cornell box and write demo/")
    demo.add_argument("--out", type=Path, default=Path("demo"))
    demo.add_argument("--workers", type=_number(int, "an integer"), default=None)
    demo.set_defaults(run=_demo)

    inspect = commands.add_parser("inspect", help="summarise a .lpv file")
    inspect.add_argument("file", metavar="FILE.lpv", type=Path)
    inspect.add_argument("--json", action="store_true", help="print one JSON object")
    inspect.add_argument("--textures", action="store_true",
                         help="also list the GPU textures made from it: name, size, format/type, bytes")
    inspect.set_defaults(run=_inspect)

    sample = commands.add_parser("sample", help="irradiance at a point, from a .lpv file")
    sample.add_argument("file", metavar="FILE.lpv", type=Path)
    sample.add_argument("point", metavar="X Y Z", type=_finite, nargs=3)
    sample.add_argument("--normal", metavar=("NX", "NY", "NZ"), type=_finite, nargs=3, default=[0.0, 1.0, 0.0],
                        help="surface normal (default +Y)")
    sample.add_argument("--json", action="store_true", help="print one JSON object")
    sample.set_defaults(run=_sample)

    render = commands.add_parser("render", help="an image of the scene lit only by a .lpv volume")
    render.add_argument("scene", metavar="SCENE", type=Path, help="glb, gltf, obj (+mtl), ply, or a zip")
    render.add_argument("file", metavar="VOLUME.lpv", type=Path)
    render.add_argument("--eye", metavar=("X", "Y", "Z"), type=_finite, nargs=3, required=True)
    render.add_argument("--at", metavar=("X", "Y", "Z"), type=_finite, nargs=3, required=True)
    render.add_argument("--fov", type=_number(float, "degrees"), default=60.0, help="vertical, degrees (60)")
    render.add_argument("--size", default="640x480", metavar="WxH")
    render.add_argument("--settings", type=Path, help="JSON file: sky, sun, lights, material overrides")
    render.add_argument("--exposure", type=_number(float, "a number"), default=None,
                        help="linear scale before sRGB (default: the 99th percentile of luminance is white)")
    render.add_argument("--probes", action="store_true", help="draw the probes over the image")
    render.add_argument("-o", "--output", type=Path, required=True, metavar="view.png")
    render.set_defaults(run=_render)

    worker = commands.add_parser("worker", help="join a Ray cluster as a bake worker")
    worker.add_argument("--address", required=True, help="the Ray head, host:port")
    worker.add_argument("--num-cpus", type=_number(int, "an integer"), default=None,
                        help="cores to offer (default: all)")
    worker.add_argument("--token-file", type=Path, default=None,
                        help="the cluster's token, as `ray get-auth-token` prints it on the head "
                             "(default: Ray's lookup: RAY_AUTH_TOKEN_PATH, then ~/.ray/auth_token)")
    worker.set_defaults(run=_worker)

    for sub in commands.choices.values():
        sub.set_defaults(prog_name=sub.prog)
    return parser


# ---- commands ------------------------------------------------------------------------------------


def _serve(args: argparse.Namespace) -> int:
    from service.main import serve

    serve(args.host, args.port, args.data_dir, args.workers)
    return 0


def _worker(args: argparse.Namespace) -> int:
    import importlib.util

    if importlib.util.find_spec("ray") is None:
        print(f"{args.prog_name}: Ray is not installed; pip install 'probebake[ray]'", file=sys.stderr)
        return EXIT_FAILED
    if args.token_file is not None and not args.token_file.is_file():
        raise UsageError("--token-file", f"no such file: {args.token_file}")
    from worker.executors import ClusterAuthError
    from worker.executors.ray_executor import run_worker

    try:
        run_worker(args.address, num_cpus=args.num_cpus, token_file=args.token_file)
    except ClusterAuthError as exc:
        print(f"{args.prog_name}: {exc}", file=sys.stderr)
        return EXIT_FAILED
    return 0


def _read_json(path: Path, argument: str) -> Any:
    if not path.is_file():
        raise UsageError(argument, f"no such file: {path}")
    try:
        return json.loads(path.read_text())
    except (ValueError, UnicodeDecodeError) as exc:
        raise UsageError(argument, f"{path} is not valid JSON ({exc})") from None


def _points_file(path: Path) -> list[list[float]]:
    body = _read_json(path, "--points")
    if isinstance(body, dict):
        body = body.get("points")
    if not isinstance(body, list) or not body:
        raise UsageError("--points", f"{path} must hold a non-empty list of [x, y, z]")
    for index, point in enumerate(body):
        ok = isinstance(point, list) and len(point) == 3 and all(
            isinstance(v, int | float) and not isinstance(v, bool) and math.isfinite(v) for v in point)
        if not ok:
            raise UsageError("--points", f"{path}: point {index} is not three finite numbers: {point!r}")
    return body


def _quality(args: argparse.Namespace) -> dict[str, Any]:
    quality = {"preset": args.preset, "rays_per_probe": args.rays, "max_bounces": args.bounces,
               "target_error": args.target_error, "seed": args.seed, "estimator": args.estimator}
    return {k: v for k, v in quality.items() if v is not None}


def _bake(args: argparse.Namespace) -> int:
    if not args.scene.exists():
        raise UsageError("SCENE", f"no such file or folder: {args.scene}")
    settings = _read_json(args.settings, "--settings") if args.settings is not None else None
    if settings is not None and not isinstance(settings, dict):
        raise UsageError("--settings", f"{args.settings} must hold a JSON object")
    points = _points_file(args.points) if args.points is not None else None
    if args.output.suffix != ".lpv":
        raise UsageError("-o", f"the output must be a .lpv file, got {args.output}")
    if args.output.is_dir():
        raise UsageError("-o", f"{args.output} is a folder")
    if args.textures is not None and args.textures.exists() and not args.textures.is_dir():
        raise UsageError("--textures", f"{args.textures} exists and is not a folder")
    quality = _quality(args)
    if args.max_probes is not None and not args.auto:
        raise UsageError("--max-probes", "only goes with --auto")
    if args.placement_error is not None and not args.auto:
        raise UsageError("--placement-error", "only goes with --auto")
    if args.base is not None and args.url is None:
        raise UsageError("--base", "needs --url: the base bake lives on that service")

    with _service(args.url, args.workers, quiet=args.quiet) as url, Client(url, token=args.token) as client:
        scene = client.upload_scene(args.scene, settings=settings)
        for warning in scene.warnings:
            print(f"warning: {warning}", file=sys.stderr)
        if args.auto:
            layout = client.create_layout(auto={"max_probes": args.max_probes, "target_error": args.placement_error,
                                                "seed": args.seed if args.placement_error is not None else None},
                                          scene=scene)
            if layout.placement is not None:
                kept = layout.placement.get("kept", "lighting")
                _say(args, f"placement by lighting: estimated surface error {layout.placement['error_before']} -> "
                           f"{layout.placement['error_after']}, {layout.placement['inserted']} probes inserted"
                           + ("" if kept == "lighting" else f", kept {kept}"))
        elif args.spacing is not None:
            layout = client.create_layout(grid=_grid_over(scene.bounds, args.spacing))
        else:
            layout = client.create_layout(grid=args.grid, points=points)
        for warning in layout.warnings:
            print(f"warning: {warning}", file=sys.stderr)
        bake = client.bake(scene, layout, quality, base=args.base)
        _say(args, f"bake {bake.id}: {layout.probe_count} probes, scene {scene.id[:19]}…")
        _follow(bake, args.quiet)
        if args.base is not None:
            kept = bake.report().get("incremental", {})
            reused = kept.get("reused", {}).get("irradiance", 0)
            why = f" ({kept['reason']})" if kept.get("reason") else ""
            print(f"reused {reused} of {layout.probe_count} probes from {args.base}{why}")
        path = bake.download_volume(args.output)
        textures = bake.download_textures(args.textures) if args.textures is not None else None
    print(f"wrote {path}")
    if textures is not None:
        print(f"wrote {args.textures}/ ({len(textures)} textures + {MANIFEST_NAME})")
    return 0


def _follow(bake: Any, quiet: bool) -> None:
    """Wait for the bake; on Ctrl-C cancel it on the service, wait for it to stop, re-raise."""
    try:
        bake.wait(progress=not quiet)
    except KeyboardInterrupt:
        # A second Ctrl-C interrupts this wait too, and leaves at once.
        print(f"\ncancelling bake {bake.id} …", file=sys.stderr, flush=True)
        bake.cancel()
        deadline = time.monotonic() + CANCEL_WAIT
        while not bake.refresh().status.terminal and time.monotonic() < deadline:
            time.sleep(0.2)
        print(f"bake {bake.id}: {bake.state.status.value}", file=sys.stderr)
        raise


def _say(args: argparse.Namespace, text: str) -> None:
    if not getattr(args, "quiet", False):
        print(text, file=sys.stderr, flush=True)


@contextmanager
def _service(url: str | None, workers: int | None, quiet: bool = False) -> Iterator[str]:
    """`url`, or the URL of a service started in this process on embedded defaults for the duration."""
    if url is not None:
        yield url
        return
    from service.main import InProcessServer

    with InProcessServer(workers=workers) as local_url:
        if not quiet:
            print(f"started a local service at {local_url}", file=sys.stderr, flush=True)
        yield local_url


# ---- files ---------------------------------------------------------------------------------------


def _load(path: Path, argument: str = "FILE.lpv"):
    from lightprobes.volume import VolumeFormatError, read_volume

    if not path.is_file():
        raise UsageError(argument, f"no such file: {path}")
    try:
        return read_volume(path)
    except VolumeFormatError as exc:
        raise UsageError(argument, str(exc)) from None


def volume_summary(volume: Any) -> dict[str, Any]:
    """Counts, bounds, metadata and error statistics of a volume, as `inspect --json` prints them."""
    import numpy as np

    from lightprobes.volume import FLAG_INSIDE, FLAG_RELOCATED, FLAG_VALID

    flags = np.asarray(volume.probe_flags)
    positions = np.asarray(volume.probe_positions, dtype=np.float64)
    valid = (flags & FLAG_VALID) != 0
    error = np.asarray(volume.probe_error, dtype=np.float64)[valid]
    metadata = dict(volume.metadata)
    for key, value in metadata.items():
        if value[:1] in "[{":
            try:
                metadata[key] = json.loads(value)
            except ValueError:
                pass
    return {
        "probes": int(positions.shape[0]),
        "valid": int(valid.sum()),
        "inside": int(((flags & FLAG_INSIDE) != 0).sum()),
        "relocated": int(((flags & FLAG_RELOCATED) != 0).sum()),
        "tets": int(np.asarray(volume.tet_vertices).shape[0]),
        "depth_resolution": int(np.asarray(volume.probe_depth).shape[1]),
        "lookup_shape": [int(n) for n in np.asarray(volume.lookup).shape],
        "bounds": {"min": positions.min(axis=0).tolist() if len(positions) else None,
                   "max": positions.max(axis=0).tolist() if len(positions) else None},
        "error": {
            "mean": float(error.mean()) if error.size else None,
            "median": float(np.median(error)) if error.size else None,
            "p95": float(np.percentile(error, 95)) if error.size else None,
            "max": float(error.max()) if error.size else None,
        },
        "metadata": metadata,
    }


def texture_listing(volume: Any) -> list[dict[str, Any]]:
    """The manifest entries of the volume's GPU textures (the service's `/textures` for the same file)."""
    from lightprobes.textures import volume_textures

    return [texture.manifest() for texture in volume_textures(volume).values()]


def _inspect(args: argparse.Namespace) -> int:
    volume = _load(args.file)
    summary = volume_summary(volume)
    if args.textures:
        summary["textures"] = texture_listing(volume)
    if args.json:
        print(json.dumps(summary))
        return 0
    print(f"{args.file}: {summary['probes']} probes ({summary['valid']} valid, {summary['inside']} inside "
          f"geometry, {summary['relocated']} relocated), {summary['tets']} tetrahedra")
    bounds = summary["bounds"]
    print(f"bounds   {_vec(bounds['min'])} .. {_vec(bounds['max'])}")
    err = summary["error"]
    if err["mean"] is not None:
        print(f"error    mean {err['mean']:.4f}  median {err['median']:.4f}  p95 {err['p95']:.4f}  "
              f"max {err['max']:.4f}")
    for key, value in sorted(summary["metadata"].items()):
        print(f"{key:<18} {json.dumps(value) if not isinstance(value, str) else value}")
    if args.textures:
        print(f"{'texture':<24} {'size':<16} {'format/type':<34} {'bytes':>10}")
        for entry in summary["textures"]:
            size = f"{entry['width']}x{entry['height']}" + (f"x{entry['depth']}" if entry["depth"] > 1 else "")
            print(f"{entry['name']:<24} {size:<16} {entry['format'] + '/' + entry['type']:<34} "
                  f"{entry['byte_length']:>10}")
    return 0


def _vec(values: list[float] | None) -> str:
    return "(" + ", ".join(f"{v:.3g}" for v in values) + ")" if values else "()"


def _sample(args: argparse.Namespace) -> int:
    import numpy as np

    from lightprobes.sampler import blended_probes, sample

    if not any(args.normal):
        raise UsageError("--normal", "must not be the zero vector")
    volume = _load(args.file)
    result = sample(volume, np.array([args.point], dtype=np.float64), np.array([args.normal], dtype=np.float64))
    probes, weights = blended_probes(result)
    out = {"irradiance": [float(v) for v in np.asarray(result.irradiance)[0]],
           "tet": int(np.asarray(result.tet)[0]),
           "probes": probes[0], "weights": weights[0]}
    if args.json:
        print(json.dumps(out))
    else:
        r, g, b = out["irradiance"]
        print(f"irradiance ({r:.6g}, {g:.6g}, {b:.6g}) in tet {out['tet']} from probes "
              + ", ".join(f"{k} ({w:.4f})" for k, w in zip(out["probes"], out["weights"], strict=True)))
    return 0


def _render(args: argparse.Namespace) -> int:
    match = re.fullmatch(r"\s*(\d+)\s*[xX]\s*(\d+)\s*", args.size)
    if not match:
        raise UsageError("--size", f"expected WxH in pixels, got {args.size!r}")
    if not args.scene.is_file():
        raise UsageError("SCENE", f"no such file: {args.scene}")
    settings = None
    if args.settings is not None:
        try:
            settings = json.loads(args.settings.read_text())
        except (OSError, ValueError) as exc:
            raise UsageError("--settings", f"cannot read {args.settings}: {exc}") from None
    volume = _load(args.file, "VOLUME.lpv")
    from worker.loaders import load_scene_file
    from worker.render import check_camera, render, write_png
    from worker.scene import SceneError

    try:
        camera = check_camera(args.eye, args.at, args.fov, int(match.group(1)), int(match.group(2)))
    except ValueError as exc:
        argument, _, reason = str(exc).partition(": ")
        raise UsageError(f"--{argument}", reason) from None
    try:
        scene = load_scene_file(args.scene, settings)
    except SceneError as exc:
        raise UsageError("SCENE", str(exc)) from None
    pixels, facts = render(scene, volume, camera, probes=args.probes, exposure=args.exposure)
    args.output.parent.mkdir(parents=True, exist_ok=True)
    write_png(args.output, pixels)
    print(f"{args.output}: {camera.width}x{camera.height}, exposure {facts['exposure']:.4g}, "
          f"{facts['hit_share']:.0%} of pixels on surfaces"
          + (f", {facts['probes_drawn']} probes drawn" if args.probes else ""))
    return 0


def _demo(args: argparse.Namespace) -> int:
    from ._demo import cornell_box_dir, find_scene, run_demo

    try:
        find_scene(cornell_box_dir())
    except FileNotFoundError as exc:
        # The example ships with the source tree, not with an installed wheel.
        print(f"{args.prog_name}: {exc} (run it from a clone of the repository)", file=sys.stderr)
        return EXIT_FAILED
    return run_demo(args.out, workers=args.workers, grid=DEMO_GRID, preset=DEMO_PRESET)


if __name__ == "__main__":
    sys.exit(main())
