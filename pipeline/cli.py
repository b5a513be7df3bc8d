"""``spslam-pipeline``: thin Click commands. Each parses its options, resolves the config and calls
one stage function; user errors print as one line with exit code 2 (tracebacks with --debug)."""

from __future__ import annotations

import functools
import sys
import typing
import warnings
from pathlib import Path

import click

from pipeline.errors import PipelineError
from pipeline.progress import stage_logger
from pipeline.recipes import dump_config, load_recipe, load_saved
from pipeline.workspace import STAGES, Workspace, atomic_write_text
from spslam.config import Config

_DEBUG = {"on": False}
PROG_NAME = "spslam-pipeline"
"""The command's name, also under ``python -m pipeline.cli``: usage lines, and shell completion's
variable ``_SPSLAM_PIPELINE_COMPLETE``."""


def _default(key: str):
    """The default of config key ``a.b`` (the dataclasses', which the base recipe spells out),
    for option help: never restated by hand."""
    return functools.reduce(getattr, key.split("."), Config())


def _choices(key: str) -> click.Choice:
    """The values of the ``Literal`` config field ``section.name``, as a Click choice."""
    section, name = key.split(".")
    hints = typing.get_type_hints(type(getattr(Config(), section)))
    return click.Choice(typing.get_args(hints[name]))

recipe_opt = click.option("--recipe", "-r", default=None,
                          help="Recipe name (pipeline/recipes/NAME.yaml) or path. Default: the "
                               "workspace's saved config, else base.")
set_opt = click.option("--set", "sets", multiple=True, metavar="KEY=VALUE",
                       help="Override a config value, e.g. --set tracking.iters=4 (repeatable).")
force_opt = click.option("--force", is_flag=True, help="Rerun even if the stage is up to date.")


def resolve_config(ws: Workspace, recipe: str | None, sets, default: str = "base"):
    """The config for a stage run: an explicit recipe, else the workspace's saved config."""
    if recipe is None and ws.config_path.exists():
        return load_saved(ws.config_path, sets)
    return load_recipe(recipe or default, sets)


def save_config(ws: Workspace, cfg) -> None:
    atomic_write_text(ws.config_path, dump_config(cfg))


def run_stage_command(ws: Path, stage: str, recipe, sets, extra, call) -> None:
    """A one-stage command: resolve the config (reads only), then, holding the workspace lock,
    ``call(workspace, cfg, log)`` and save the resolved config. Nothing is written unlocked."""
    workspace = Workspace(ws)
    cfg = resolve_config(workspace, recipe, tuple(sets) + tuple(extra))
    with workspace.lock():
        call(workspace, cfg, stage_logger(workspace.log_path(stage)))
        save_config(workspace, cfg)


@click.group(context_settings={"help_option_names": ["-h", "--help"]})
@click.option("--debug", is_flag=True, help="Show full tracebacks on errors.")
@click.version_option(package_name="spslam-pipeline")
def cli(debug: bool) -> None:
    """Offline SP-SLAM pipeline: RGB-D recordings to trajectories, meshes and reports."""
    _DEBUG["on"] = debug


@cli.command()
@click.argument("out", type=click.Path(path_type=Path))
@click.option("--frames", default=300, show_default=True, help="Number of frames.")
@click.option("--width", default=640, show_default=True)
@click.option("--height", default=480, show_default=True)
@click.option("--noise/--clean", default=False, show_default=True,
              help="Kinect-like depth and colour noise.")
@click.option("--seed", default=0, show_default=True)
@click.option("--family", type=click.Choice(["default", "wide"]), default="default",
              show_default=True,
              help="Scene family: default (one room and path kind, what the tests and the tuned "
                   "settings know) or wide (room, furniture, textures, lighting, exposure, camera "
                   "speed and path kind drawn per seed; recorded in synth.json).")
@click.option("--raycaster", type=click.Choice(["auto", "open3d", "torch"]), default="auto",
              show_default=True, help="Ray caster: open3d (CPU), torch (any device), auto: open3d "
                                      "on the CPU when installed, else torch.")
@click.option("--device", default="cpu", show_default=True,
              help="Device of the torch ray caster (cpu, cuda, cuda:N).")
def synth(out: Path, frames: int, width: int, height: int, noise: bool, seed: int, family: str,
          raycaster: str, device: str) -> None:
    """Generate a synthetic indoor RGB-D scene in TUM layout at OUT."""
    from pipeline.progress import progress_bar
    from pipeline.synth.synth import SynthOptions, generate

    try:
        opts = SynthOptions(frames=frames, width=width, height=height, seed=seed, noise=noise,
                            family=family)
    except ValueError as e:
        raise click.BadParameter(str(e)) from None
    with progress_bar(frames, "synth", "frame") as bar:
        res = generate(out, opts, progress=lambda i, n: bar.update(1), raycaster=raycaster,
                       device=device)
    click.echo(f"synth: {res.frames} frames at {width}x{height} written to {res.root}")


_INGEST_OPTIONS = (
    click.option("--format", "fmt", default=None, type=_choices("ingest.format"),
                 help=f"Source layout (default: the recipe's, {_default('ingest.format')} in the "
                      "base recipe: detected from the files)."),
    click.option("--stride", type=int, default=None, help="Keep every N-th frame."),
    click.option("--start", "first", type=int, default=None, help="First frame to keep."),
    click.option("--end", type=int, default=None, help="One past the last frame to keep."),
)


def ingest_options(f):
    """ingest's source options (``--format --stride --start --end``), on ``ingest`` and ``run``."""
    for opt in reversed(_INGEST_OPTIONS):
        f = opt(f)
    return f


def ingest_sets(fmt, stride, first, end) -> list[str]:
    """The ``ingest.*`` overrides the source options stand for."""
    return [f"ingest.{k}={v}" for k, v in
            (("format", fmt), ("stride", stride), ("start", first), ("end", end)) if v is not None]


@cli.command()
@click.argument("src", type=click.Path(path_type=Path))
@click.argument("ws", type=click.Path(path_type=Path))
@ingest_options
@recipe_opt
@set_opt
@force_opt
def ingest(src, ws, fmt, stride, first, end, recipe, sets, force) -> None:
    """Convert the recording SRC into WS/ingest/scan.mcap."""
    from pipeline.stages import ingest as stage

    run_stage_command(ws, "ingest", recipe, sets, ingest_sets(fmt, stride, first, end),
                      lambda w, cfg, log: stage.run(w, cfg, src, force=force, log=log))


@cli.command()
@click.argument("ws", type=click.Path(path_type=Path))
@click.option("--device", default=None, metavar="cpu|cuda|cuda:N",
              help="Torch device: cpu, cuda or cuda:N (default: the config's, "
                   f"{_default('device')} in the base recipe).")
@recipe_opt
@set_opt
@force_opt
def slam(ws, device, recipe, sets, force) -> None:
    """Run the SLAM pass on WS's ingested scan (resumes from the newest checkpoint)."""
    from pipeline.stages import slam as stage

    extra = (f"device={device}",) if device else ()
    run_stage_command(ws, "slam", recipe, sets, extra,
                      lambda w, cfg, log: stage.run(w, cfg, force=force, log=log))


@cli.command()
@click.argument("ws", type=click.Path(path_type=Path))
@click.option("--iters", type=int, default=None,
              help=f"Refinement iterations K (default: the config's, {_default('refine.iters')} "
                   "in the base recipe); 0 passes the slam outputs through unchanged.")
@recipe_opt
@set_opt
@force_opt
def refine(ws, iters, recipe, sets, force) -> None:
    """Refine all of WS's poses and the scene model jointly after the SLAM pass (resumes from the
    newest checkpoint)."""
    from pipeline.stages import refine as stage

    extra = (f"refine.iters={iters}",) if iters is not None else ()
    run_stage_command(ws, "refine", recipe, sets, extra,
                      lambda w, cfg, log: stage.run(w, cfg, force=force, log=log))


@cli.command()
@click.argument("ws", type=click.Path(path_type=Path))
@click.option("--step", type=float, default=None,
              help=f"Marching-cubes grid step in metres (default: the config's, "
                   f"{_default('mesh.step')} in the base recipe).")
@click.option("--cull", type=_choices("mesh.cull"), default=None,
              help=f"Culling rule (default: the config's, {_default('mesh.cull')} in the base "
                   "recipe).")
@recipe_opt
@set_opt
@force_opt
def mesh(ws, step, cull, recipe, sets, force) -> None:
    """Extract, cull and clean WS's mesh from the scene model (refine's when done, else slam's)."""
    from pipeline.stages import mesh as stage

    extra = tuple(f"mesh.{k}={v}" for k, v in (("step", step), ("cull", cull)) if v is not None)
    run_stage_command(ws, "mesh", recipe, sets, extra,
                      lambda w, cfg, log: stage.run(w, cfg, force=force, log=log))


@cli.command()
@click.argument("ws", type=click.Path(path_type=Path))
@click.option("--size", type=int, default=None,
              help=f"Texture atlas width and height in texels (default: the config's, "
                   f"{_default('texture.size')} in the base recipe).")
@click.option("--mode", type=_choices("texture.mode"), default=None,
              help=f"Texel colours from the colour field, or projected from the input frames "
                   f"(default: the config's, {_default('texture.mode')} in the base recipe).")
@recipe_opt
@set_opt
@force_opt
def texture(ws, size, mode, recipe, sets, force) -> None:
    """UV-unwrap WS's culled mesh, bake its texture and export GLB and OBJ + MTL + PNG."""
    from pipeline.stages import texture as stage

    extra = tuple(f"texture.{k}={v}" for k, v in (("size", size), ("mode", mode))
                  if v is not None)
    run_stage_command(ws, "texture", recipe, sets, extra,
                      lambda w, cfg, log: stage.run(w, cfg, force=force, log=log))


@cli.command("eval")
@click.argument("ws", required=False, type=click.Path(path_type=Path))
@click.option("--gt-traj", type=click.Path(path_type=Path), default=None,
              help="Ground-truth TUM trajectory (default: the poses the workspace's scan carries).")
@click.option("--gt-mesh", type=click.Path(path_type=Path), default=None,
              help="Ground-truth mesh in metres (PLY, OBJ, ...).")
@click.option("--traj", type=click.Path(path_type=Path), default=None,
              help="External mode: the estimated TUM trajectory of any system.")
@click.option("--mesh", type=click.Path(path_type=Path), default=None,
              help="External mode: the reconstructed mesh of any system.")
@click.option("--out", type=click.Path(path_type=Path), default=None,
              help="External mode: the output folder (replaced atomically).")
@click.option("--align", type=_choices("eval.align"), default=None,
              help=f"Trajectory alignment before ATE (default: the config's, "
                   f"{_default('eval.align')} in the base recipe).")
@recipe_opt
@set_opt
@force_opt
def eval_cmd(ws, gt_traj, gt_mesh, traj, mesh, out, align, recipe, sets, force) -> None:
    """Evaluate workspace WS into WS/eval (metrics.json, report.md, report.html, PNG plots), or,
    with --out DIR, a third-party --traj/--mesh against --gt-traj/--gt-mesh, same protocol."""
    from pipeline.stages import evaluate as stage

    extra = (f"eval.align={align}",) if align else ()
    if out is not None:
        if ws is not None:
            raise click.UsageError("give either a workspace WS or --out DIR, not both")
        cfg = load_recipe(recipe or "base", tuple(sets) + extra)
        stage.run_external(traj, mesh, gt_traj, gt_mesh, out, cfg.eval, log=click.echo)
        return
    if ws is None:
        raise click.UsageError("give a workspace WS, or --out DIR with --traj / --mesh")
    if traj is not None or mesh is not None:
        raise click.UsageError("--traj and --mesh belong to the external mode (with --out DIR)")
    run_stage_command(ws, "eval", recipe, sets, extra,
                      lambda w, cfg, log: stage.run(w, cfg, gt_traj=gt_traj, gt_mesh=gt_mesh,
                                                    force=force, log=log))


@cli.command("run")
@click.argument("paths", nargs=-1, required=True, metavar="[SRC] WS",
                type=click.Path(path_type=Path))
@click.option("--from", "start", default=None, type=click.Choice(STAGES),
              help="First stage to run (default: ingest).")
@click.option("--to", "stop", default=None, type=click.Choice(STAGES),
              help="Last stage to run (default: eval).")
@click.option("--device", default=None, metavar="cpu|cuda|cuda:N",
              help="Torch device: cpu, cuda or cuda:N (default: the config's, "
                   f"{_default('device')} in the base recipe).")
@click.option("--gt-traj", type=click.Path(path_type=Path), default=None,
              help="Ground-truth trajectory for eval (TUM; default: the scan's).")
@click.option("--gt-mesh", type=click.Path(path_type=Path), default=None,
              help="Ground-truth mesh for eval's reconstruction metrics (default: the one the "
                   "source carries, e.g. synth's mesh.ply).")
@ingest_options
@recipe_opt
@set_opt
@force_opt
def run_cmd(paths, start, stop, device, gt_traj, gt_mesh, fmt, stride, first, end, recipe, sets,
            force) -> None:
    """Run the stage chain ingest -> slam -> refine -> mesh -> texture -> eval on recording SRC
    into workspace WS, skipping stages that are up to date. SRC may be left out with --from after
    ingest."""
    from pipeline.runner import run_chain

    if len(paths) > 2:
        raise click.UsageError("give at most two paths: [SRC] WS")
    src, ws = (None, paths[0]) if len(paths) == 1 else paths
    workspace = Workspace(ws)
    extra = ((f"device={device}",) if device else ()) + tuple(ingest_sets(fmt, stride, first, end))
    cfg = resolve_config(workspace, recipe, tuple(sets) + extra)
    if src is None and (start is None or start == "ingest"):
        rec = workspace.record("ingest") if workspace.manifest_path.exists() else None
        if rec is None or rec.get("status") != "done":
            raise click.UsageError("give the source recording SRC, or --from a stage after "
                                   "ingest")
        start = "slam"  # the workspace's scan is already ingested
    with workspace.lock():
        save_config(workspace, cfg)
        run_chain(workspace, cfg, src=src, start=start, stop=stop, force=force, echo=click.echo,
                  gt_traj=gt_traj, gt_mesh=gt_mesh)
    if (stop or "eval") == "eval" and workspace.artifact("eval", "report_html").exists():
        click.echo(f"run: report at {workspace.artifact('eval', 'report_html')}")


@cli.command("export")
@click.argument("ws", type=click.Path(path_type=Path, exists=True, file_okay=False))
@click.option("--format", "fmt", required=True,
              type=click.Choice(("colmap", "nerfstudio", "open3d", "ply")),
              help="colmap: text model + images; nerfstudio: transforms.json + images, depth and "
                   "a point cloud; open3d: PinholeCameraTrajectory JSON + colour and depth; "
                   "ply: fused point cloud.")
@click.option("--out", type=click.Path(path_type=Path, file_okay=False), default=None,
              help="Output folder, replaced atomically (default: WS/export/FORMAT).")
@click.option("--every", type=click.IntRange(min=1), default=1, show_default=True,
              help="Export every N-th frame.")
@click.option("--voxel", type=click.FloatRange(min=0, min_open=True), default=0.01,
              show_default=True, help="Voxel size of the fused point cloud, metres.")
def export_cmd(ws: Path, fmt: str, out: Path | None, every: int, voxel: float) -> None:
    """Export WS's final trajectory (refine's, else slam's) with its scan's frames for COLMAP,
    nerfstudio or Open3D, or as a fused point cloud."""
    from pipeline.export import ExportOptions, export

    workspace = Workspace(ws)
    workspace.require_existing()
    cfg = resolve_config(workspace, None, ())
    export(workspace, fmt, out, ExportOptions(every, voxel, cfg.volume.max_depth),
           log=stage_logger(workspace.log_path("export")))


@cli.command("pretrain-encoder")
@click.option("--out", required=True, type=click.Path(path_type=Path),
              help="Output weights file (.pt); NAME.json, NAME_loss.json and NAME_loss.png go "
                   "beside it.")
@click.option("--recipe", "-r", default=None, type=click.Path(path_type=Path),
              help="Pretraining recipe (default: pipeline/recipes/pretrain/encoder.yaml, the "
                   "shipped weights' recipe).")
@set_opt
def pretrain_encoder(out: Path, recipe: Path | None, sets) -> None:
    """Pretrain the point encoder on procedural shapes (seeded, deterministic on the CPU)."""
    from pipeline.pretrain_encoder import run_pretrain
    from pipeline.recipes import load_pretrain_recipe

    run_pretrain(out, load_pretrain_recipe(recipe, tuple(sets)), log=click.echo)


@cli.command()
@click.argument("ws", type=click.Path(path_type=Path, exists=True, file_okay=False))
@click.option("--json", "as_json", is_flag=True,
              help="Print the rows as JSON (a list of objects, one per stage) instead.")
def status(ws: Path, as_json: bool) -> None:
    """Print the table of stages of workspace WS."""
    workspace = Workspace(ws)
    workspace.require_existing()
    rows = workspace.status_rows()
    if as_json:
        import json

        click.echo(json.dumps(rows, indent=2))
        return
    click.echo(f"{'stage':<8} {'status':<12} {'key':<13} {'wall s':>8}  ended / error")
    for r in rows:
        wall = f"{r['wall_s']:.1f}" if r["wall_s"] is not None else ""
        tail = r["error"] if r["status"] == "failed" else r["ended"]
        click.echo(f"{r['stage']:<8} {r['status']:<12} {r['key']:<13} {wall:>8}  {tail}")


@cli.command()
@click.argument("scans", type=click.Path(path_type=Path))
@click.option("--out", "root", required=True, type=click.Path(path_type=Path),
              help="Root folder: one workspace ROOT/<name> per scan, and the batch summary.")
@click.option("--scheduler", default="local", show_default=True, metavar="local|ADDRESS|slurm",
              help="An embedded local cluster, a running Dask scheduler (tcp://host:port), or "
                   "SLURM jobs (dask-jobqueue, settings from the batch file).")
def batch(scans: Path, root: Path, scheduler: str) -> None:
    """Run every scan listed in SCANS (YAML) through the stage chain on a Dask cluster."""
    from pipeline.batch.batch import ScanFailed, run_batch
    from pipeline.batch.batch_spec import load_batch

    rows = run_batch(load_batch(scans), root, scheduler, echo=click.echo)
    failed = [r["name"] for r in rows if r["status"] != "done"]
    click.echo(f"batch: {len(rows) - len(failed)} of {len(rows)} scans done; summary in "
               f"{root / 'batch_summary.md'}")
    if failed:
        raise ScanFailed(f"{scans}: {len(failed)} scan(s) failed: {', '.join(failed)}")


@cli.command("archive")
@click.argument("ws", type=click.Path(path_type=Path, exists=True, file_okay=False))
@click.argument("out", type=click.Path(path_type=Path, dir_okay=False))
def archive_cmd(ws: Path, out: Path) -> None:
    """Pack workspace WS (input MCAP, done stages' outputs, config, manifest, versions,
    SHA256SUMS) into one .tar.zst file OUT."""
    from pipeline.archive.archive import write_archive

    info = write_archive(Workspace(ws), out)
    click.echo(f"archive: {info.members} members ({', '.join(info.stages)}), "
               f"{out.stat().st_size / 1e6:.2f} MB written to {out}")


@cli.command()
@click.argument("archive", type=click.Path(path_type=Path, dir_okay=False))
@click.option("--rerun", "rerun_dir", type=click.Path(path_type=Path, file_okay=False),
              default=None, help="Re-execute the archived stages in this new workspace and "
                                 "compare the trajectory and metrics with the archived ones.")
@click.option("--max-member-bytes", type=click.IntRange(min=1), default=None,
              help="Refuse archive members larger than this (default 8 GiB).")
def verify(archive: Path, rerun_dir: Path | None, max_member_bytes: int | None) -> None:
    """Check ARCHIVE's hashes and manifest; with --rerun DIR, reproduce it."""
    from pipeline.archive.archive import verify_archive
    from pipeline.archive.archive_io import MAX_MEMBER_BYTES
    from pipeline.archive.reproduce import rerun_archive

    limit = max_member_bytes or MAX_MEMBER_BYTES
    info = verify_archive(archive, limit)
    click.echo(f"verify: {archive}: {info.members} members, every hash and the manifest agree "
               f"(stages {', '.join(info.stages)}; code {info.versions.get('code_version')})")
    if rerun_dir is not None:
        rerun_archive(archive, rerun_dir, limit, echo=click.echo)
        click.echo(f"verify: the rerun in {rerun_dir} reproduces the archive")


def _one_line_warning(message, category, filename, lineno, line=None) -> str:
    return f"warning: {message}\n"


def _click_line(e: click.ClickException) -> str:
    """Click's usage or parameter error as one line, prefixed with the command it concerns."""
    msg = " ".join(e.format_message().split())
    ctx = getattr(e, "ctx", None)
    return f"{ctx.command_path}: {msg}" if ctx is not None else msg


def main(argv: list[str] | None = None) -> None:
    """Console entry point: one-line errors, exit code 2 for user errors."""
    warnings.formatwarning = _one_line_warning
    try:
        cli.main(args=argv, prog_name=PROG_NAME, standalone_mode=False)
    except click.exceptions.Abort:
        click.echo("aborted", err=True)
        sys.exit(130)
    except click.ClickException as e:
        click.echo(f"error: {_click_line(e)}", err=True)
        sys.exit(e.exit_code)
    except PipelineError as e:
        if _DEBUG["on"]:
            raise
        click.echo(f"error: {' '.join(str(e).split())}", err=True)  # one line, always
        sys.exit(e.exit_code)
    except KeyboardInterrupt:
        click.echo("interrupted", err=True)
        sys.exit(130)


if __name__ == "__main__":
    main()
