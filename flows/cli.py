"""The `clusterte` command line: run the pipeline or one stage, render, manage the archive."""

from __future__ import annotations

import argparse
import json
import os
import sys
from pathlib import Path


def _env_defaults() -> None:
    # The numeric mode is already in place (importing `flows` applied it, before numpy):
    # CLUSTERTE_NUMERICS=native runs unpinned; see clusterte.numerics.
    os.environ.setdefault("PREFECT_HOME", str(Path(".prefect").resolve()))
    os.environ.setdefault("PREFECT_SERVER_ANALYTICS_ENABLED", "false")
    os.environ.setdefault("PREFECT_LOGGING_LEVEL", "INFO")
    # Prefect's default 20 s is too short for the temporary server on a busy 2-core machine
    # (seen: `make run` beside another pipeline timed out before its first stage).
    os.environ.setdefault("PREFECT_SERVER_EPHEMERAL_STARTUP_TIMEOUT_SECONDS", "120")


def _check_config(path: str):
    from clusterte.config import load_config

    return load_config(path)


def cmd_run(args) -> int:
    _check_config(args.config)
    if args.runner == "dask" and not args.address:
        raise SystemExit(
            "--runner dask needs --address tcp://HOST:PORT of a running dask scheduler"
        )
    from flows.pipeline import pipeline

    res = pipeline(args.config, args.address if args.runner == "dask" else None, until=args.until)
    if res.evaluation is not None:
        print(f"\nresults: {res.evaluation.results_md}")
        if args.publish:
            for path in _publish(res.evaluation.out_dir, args.config):
                print(f"published {path}")
        # The last line: does this machine reproduce the committed summary (issue #29)?
        print(res.evaluation.reproduction_line)
        if args.require_reproduction and res.evaluation.reproduction == "beyond":
            return 3
    return 0


def _publish(out_dir: Path, config: str) -> list[Path]:
    """Copy a run's summary.json and results.md to docs/results/<config name>-*."""
    from clusterte.config import load_config
    from flows.provenance import publish

    return publish(out_dir, load_config(config).name)


def cmd_robustness(args) -> int:
    from clusterte.config import load_robustness_config

    load_robustness_config(args.config)
    from flows.robustness import robustness

    res = robustness(args.config, args.address, draws=args.draws, publish_results=args.publish)
    print(f"\nresults: {res.files.results}")
    return 0


def cmd_recluster(args) -> int:
    """The scheduled deployment's re-clustering, now: the config's whole current archive (field
    uploads included), a new version when something arrived, alias ``current`` moved."""
    _check_config(args.config)
    from flows.recluster import recluster

    try:
        c = recluster(args.config)
    except FileNotFoundError as err:
        raise SystemExit(str(err)) from None
    print(json.dumps(_cluster_report(c), indent=2, default=str))
    return 0


def _cluster_report(c) -> dict:
    """What a user wants to see of a re-clustering's ``ClusterArtifact``."""
    return {
        "model_dir": c.model_dir,
        "version": c.version,
        "skipped": c.skipped,
        "n_experiences": c.n_experiences,
        "n_clusters": c.n_clusters,
        "scores": c.scores,
    }


def cmd_serve(args) -> int:
    _check_config(args.config)
    from flows.field import serve

    serve(
        args.config,
        args.host,
        args.port,
        args.state_dir,
        workers=args.workers,
        address=args.address,
        ssl_keyfile=args.ssl_keyfile,
        ssl_certfile=args.ssl_certfile,
        archive_root=args.archive_root,
        max_live=args.max_live,
        max_live_mb=args.max_live_mb,
        keep_active=args.keep_active,
        evict_after=args.evict_after,
        expire_after=args.expire_after,
    )
    return 0


def _positive_int(text: str) -> int:
    value = int(text)
    if value < 1:
        raise argparse.ArgumentTypeError(f"must be >= 1, got {value}")
    return value


def cmd_field_sim(args) -> int:
    _check_config(args.config)
    from concurrent.futures import ThreadPoolExecutor, as_completed

    import pandas as pd

    from clusterte.field import FieldClient, FieldRequestError
    from clusterte.field.robots import run_field_robot
    from flows.field import FIELD_ROBOT_START, field_jobs
    from flows.field_process import token as service_token

    first = FIELD_ROBOT_START if args.first is None else args.first
    jobs, repertoire_id = field_jobs(args.config, args.robots, args.method, first)
    model = args.model if args.model == "current" else int(args.model)
    token = service_token()
    if args.cafile and not Path(args.cafile).is_file():
        raise SystemExit(f"--cafile {args.cafile} not found")
    connect = {"token": token, "retry_window": args.retry_window, "verify": args.cafile or True}
    with FieldClient(args.url, **connect) as client:
        try:
            health = client.health()
        except FieldRequestError as err:
            raise SystemExit(f"{args.url}: {err}") from None
    print(f"{args.url}: {health}")

    def robot(job):
        with FieldClient(args.url, **connect) as client:
            return run_field_robot(
                job, client, repertoire_id, model, action_seconds=args.action_seconds
            )

    rows: list = [None] * len(jobs)
    done = 0
    with ThreadPoolExecutor(max_workers=args.concurrency) as pool:
        futures = {pool.submit(robot, job): i for i, job in enumerate(jobs)}
        for fut in as_completed(futures):
            i, job = futures[fut], jobs[futures[fut]]
            try:
                steps, record = fut.result()
            except FieldRequestError as err:
                print(f"{job.robot_id}: refused by the service: {err}", file=sys.stderr)
                for f in futures:
                    f.cancel()
                return 2
            done += 1
            print(
                f"[{done}/{len(jobs)}] {job.robot_id} ({args.method}, model "
                f"{record['model_version']}): {len(steps)} actions, "
                f"{int(steps['reached'].sum())} targets reached; archived: "
                f"{record['closed']['archived']}"
            )
            rows[i] = steps
    rows = [r for r in rows if r is not None]
    if args.out and rows:
        pd.concat(rows, ignore_index=True).to_parquet(args.out, index=False)
        print(f"steps: {args.out}")
    return 0


def _stage_report(res, stage: str) -> dict:
    """The few facts of a stage's artifact a user wants to see after running it."""
    if stage == "evolve":
        r = res.repertoire
        return {"repertoire": r.table, "repertoire_id": r.repertoire_id, "final": r.final}
    return {"out_dir": res.evaluation.out_dir, "results": res.evaluation.results_md}


def cmd_stage(stage: str):
    def run(args) -> int:
        _check_config(args.config)
        from flows.pipeline import pipeline

        kwargs = {}
        if stage == "evaluate":
            kwargs = {"test_conditions": args.test_conditions, "out_dir": args.out}
            if args.test_conditions:
                from clusterte.sim.conditions import load_condition_list

                load_condition_list(args.test_conditions)
        res = pipeline(args.config, args.address, until=stage, **kwargs)
        print(json.dumps(_stage_report(res, stage), indent=2, default=str))
        return 0

    return run


def _render_specs(path: str):
    """One spec (a condition file), or every spec of a list or a distribution file."""
    from clusterte.sim.conditions import (
        load_condition,
        load_condition_list,
        load_distribution,
        read_yaml,
    )

    data = read_yaml(path)
    if isinstance(data, list):
        return load_condition_list(path)
    if isinstance(data, dict) and "conditions" in data:
        return [c.spec for c in load_distribution(path).conditions]
    return [load_condition(path)]


def _contact_sheet(pngs: list[Path], out: Path, columns: int = 4) -> Path:
    from PIL import Image, ImageDraw

    images = [Image.open(p).convert("RGB") for p in pngs]
    w, h = images[0].size
    rows = -(-len(images) // columns)
    sheet = Image.new("RGB", (columns * w, rows * (h + 20)), "white")
    draw = ImageDraw.Draw(sheet)
    for i, (img, path) in enumerate(zip(images, pngs, strict=True)):
        x, y = (i % columns) * w, (i // columns) * (h + 20)
        sheet.paste(img, (x, y + 20))
        draw.text((x + 6, y + 4), path.stem, fill="black")
    sheet.save(out)
    return out


def cmd_render(args) -> int:
    import numpy as np
    import pandas as pd

    from clusterte.sim.render import render_rollout

    specs = _render_specs(args.condition)
    if args.repertoire:
        rep = pd.read_parquet(args.repertoire)
        if not 0 <= args.policy < len(rep):
            raise SystemExit(f"--policy must be in 0..{len(rep) - 1} for {args.repertoire}")
        params = rep[[f"p{i:02d}" for i in range(36)]].to_numpy()[args.policy]
    else:
        params = np.random.default_rng(args.policy).random(36)
    settings = _check_config(args.config).sim.settings() if args.config else None
    if len(specs) == 1 and not args.out_dir:
        spec = specs[0]
        out = Path(args.out or f"{spec.name}.png")
        gif = out.with_suffix(".gif") if args.gif else None
        print(json.dumps(render_rollout(spec, params, out, gif, settings), indent=2))
        return 0
    out_dir = Path(args.out_dir or "renders")
    out_dir.mkdir(parents=True, exist_ok=True)
    pngs, results = [], {}
    for spec in specs:
        png = out_dir / f"{spec.name}.png"
        gif = png.with_suffix(".gif") if args.gif else None
        results[spec.name] = render_rollout(spec, params, png, gif, settings)
        pngs.append(png)
        print(f"{png}: {json.dumps(results[spec.name])}")
    print(f"contact sheet: {_contact_sheet(pngs, out_dir / 'all_conditions.png')}")
    return 0


def cmd_schedule(args) -> int:
    _check_config(args.config)
    from flows.deploy import WORK_POOL, recluster_deployment

    if args.serve:
        from prefect import serve

        print(f"serving the re-clustering of {args.config} on its schedule (Ctrl-C stops)")
        serve(recluster_deployment(args.config))
        return 0
    dep = recluster_deployment(args.config, work_pool=args.work_pool or WORK_POOL)
    dep_id = dep.apply()
    print(
        f"deployment {dep.name} ({dep_id}) on work pool {args.work_pool or WORK_POOL}: start a worker with `prefect worker start --pool {args.work_pool or WORK_POOL}`"
    )
    return 0


def _archive_target(args) -> tuple[str, str, int]:
    """Archive root, repertoire id and size: from flags, else the manifest, else the config's pointer."""
    root = args.root
    if root is None and args.config:
        from flows.recluster import pointer_path
        from tasks.artifacts import load_pointer

        pointer = pointer_path(_check_config(args.config))
        if not pointer.is_file():
            raise SystemExit(
                f"{pointer} not found: run `clusterte run {args.config}` first, or pass --root"
            )
        root = str(load_pointer(pointer).archive_root)
    if root is None:
        raise SystemExit("name the archive with --root DIR or --config CONFIG")
    manifest = Path(root) / "manifest.json"
    rep_id, n = args.repertoire_id, args.n_policies
    if (rep_id is None or n is None) and manifest.is_file():
        m = json.loads(manifest.read_text())
        rep_id, n = rep_id or m["repertoire_id"], n or m["n_policies"]
    if rep_id is None or n is None:
        raise SystemExit(
            f"{root} is not an archive yet: a new archive needs --repertoire-id and --n-policies"
        )
    return root, rep_id, int(n)


def _archive_bounds(args, rep_id: str, n: int):
    """Plausibility bounds from --repertoire (recorded by a new archive's first upload)."""
    if not args.repertoire:
        return None
    import pandas as pd

    from clusterte.archive import OutcomeBounds

    repertoire = pd.read_parquet(args.repertoire)
    if len(repertoire) != n:
        raise SystemExit(
            f"--repertoire {args.repertoire} has {len(repertoire)} policies, the archive {n}"
        )
    return OutcomeBounds.from_repertoire(repertoire, rep_id)


def cmd_archive(args) -> int:
    from clusterte.archive import ArchiveValidationError, ExperienceArchive, validate_file

    root, rep_id, n = _archive_target(args)
    try:
        archive = ExperienceArchive(root, rep_id, n, bounds=_archive_bounds(args, rep_id, n))
        if args.action == "ingest":
            print(archive.ingest_file(args.file))
        elif args.action == "validate":
            print(validate_file(args.file, rep_id, n, archive=archive))
        else:
            print(json.dumps(archive.stats(), indent=2, default=str))
    except ArchiveValidationError as err:
        print(f"rejected, the archive is unchanged: {err}", file=sys.stderr)
        return 2
    except ValueError as err:  # another repertoire's archive, or other bounds than recorded
        print(f"error: {err}", file=sys.stderr)
        return 2
    return 0


def cmd_methods(args) -> int:
    """Print the method registry: name, what it needs, its report family, served or not."""
    from clusterte.methods import specs

    rows = []
    for s in specs():
        needs = (
            ["fleet model", *sorted(p.value for p in s.model_parts)]
            if s.fleet_model
            else [f"fleet prior: {s.fleet_prior.value}"]
            if s.fleet_prior
            else [f"oracle table: {s.oracle.value}"]
            if s.oracle
            else ["simulation only"]
        )
        rows.append((s.name, ", ".join(needs), s.row.value, "yes" if s.field else "no", s.summary))
    if args.json:
        keys = ("name", "needs", "family", "field", "summary")
        print(json.dumps([dict(zip(keys, r, strict=True)) for r in rows], indent=2))
        return 0
    width = max(len(r[0]) for r in rows)
    nw = max(len(r[1]) for r in rows)
    print(f"{'method':<{width}}  {'needs':<{nw}}  {'family':<11}  field  summary")
    for name, needs, family, field, summary in rows:
        print(f"{name:<{width}}  {needs:<{nw}}  {family:<11}  {field:<5}  {summary}")
    return 0


def build_parser() -> argparse.ArgumentParser:
    from clusterte.methods import HEADLINE

    p = argparse.ArgumentParser(
        prog="clusterte",
        description="Collaborative learning of priors for repertoire-based robot adaptation (Prefect + MLflow).",
    )
    sub = p.add_subparsers(dest="command", required=True)

    r = sub.add_parser(
        "run",
        help="run the whole pipeline (cached stages) on a config",
        description="Evolve, evaluate conditions, fit the basis, deploy the fleet, re-cluster, evaluate.",
    )
    r.add_argument("config", help="experiment config, e.g. configs/quick.yaml")
    r.add_argument(
        "--runner",
        choices=["local", "dask"],
        default="local",
        help="where rollouts run (default: local process pool)",
    )
    r.add_argument(
        "--address", help="dask scheduler address for --runner dask, e.g. tcp://127.0.0.1:8786"
    )
    r.add_argument(
        "--until",
        default="evaluate",
        choices=["evolve", "conditions", "basis", "fleet", "recluster", "evaluate"],
        help="stop after this stage",
    )
    r.add_argument(
        "--require-reproduction",
        action="store_true",
        help="exit with status 3 if the summary differs from the committed "
        "docs/results/<config>-summary.json beyond its headline comparisons' intervals",
    )
    r.add_argument(
        "--publish",
        action="store_true",
        help="copy the run's summary.json and results.md to docs/results/<config name>-* "
        "(what the README quotes; commit them with the code that made them)",
    )
    r.set_defaults(func=cmd_run)

    rc = sub.add_parser(
        "recluster",
        help="re-cluster the config's whole archive now (as the scheduled deployment does)",
        description="Re-cluster every experience of the config's current archive (the fleet's "
        "and any uploaded since, e.g. field robots'): a new model version in its store when "
        "something arrived, registered in MLflow with the alias 'current'; otherwise it "
        "reports the model fitted on them. The pipeline's own re-clustering after each fleet "
        "wave is `clusterte run CONFIG --until recluster`.",
    )
    rc.add_argument("config")
    rc.set_defaults(func=cmd_recluster)

    for stage, helptext in (
        ("evolve", "evolve the repertoire (MAP-Elites)"),
        ("evaluate", "evaluate every method on test conditions"),
    ):
        s = sub.add_parser(
            stage,
            help=helptext,
            description=f"{helptext}; earlier stages come from the cache (or run).",
        )
        s.add_argument("config")
        s.add_argument("--address", help="dask scheduler address (optional)")
        if stage == "evaluate":
            s.add_argument(
                "--test-conditions",
                help="YAML list of condition specs (DESIGN.md format) to use as the novel test set",
            )
            s.add_argument("--out", help="directory for summary.json, results.md, plots and tables")
        s.set_defaults(func=cmd_stage(stage))

    rb = sub.add_parser(
        "robustness",
        help="the pipeline over a family of drawn deployments, pooled (issue #23)",
        description="Draw fleet worlds, reality gaps and fleet sizes from a robustness config "
        "(e.g. configs/robustness.yaml), run the pipeline on each (the base config's first "
        "three stages shared) and pool the comparisons by random effects.",
    )
    rb.add_argument("config", help="robustness config, e.g. configs/robustness.yaml")
    rb.add_argument("--draws", type=int, help="run only the first N draws")
    rb.add_argument("--address", help="dask scheduler address (optional)")
    rb.add_argument(
        "--publish",
        action="store_true",
        help="copy the study's summary, results, plots and diagnostics to docs/results/"
        "robustness-* (what the README quotes; commit them with the code that made them)",
    )
    rb.set_defaults(func=cmd_robustness)

    sv = sub.add_parser(
        "serve",
        help="the field service: robots adapt with the fleet's model over HTTP (issue #24)",
        description="Serve the config's adaptation context, archive and re-clustering model "
        "store to field robots (OpenAPI at /docs). Binds 127.0.0.1 by default; on any other "
        "address it needs CLUSTERTE_TOKEN (robots send 'Authorization: Bearer <token>').",
    )
    sv.add_argument(
        "config", help="the experiment config whose pipeline ran, e.g. configs/quick.yaml"
    )
    sv.add_argument("--host", default="127.0.0.1")
    sv.add_argument("--port", type=int, default=8765)
    sv.add_argument("--state-dir", help="session journals (default: <output_dir>/field)")
    sv.add_argument(
        "--workers",
        type=int,
        default=0,
        help="plan in N worker processes, one core each, behind this address: each session "
        "is redirected to the worker that owns it; a worker that dies is restarted and its "
        "sessions continue on another (default 0: plan in the service's process)",
    )
    sv.add_argument(
        "--address",
        help="plan on the workers of this Dask scheduler, e.g. on other machines "
        "(tcp://10.0.0.5:8786): one session actor per worker; they need the config's outputs "
        "and the state directory at the same paths (a shared file system)",
    )
    sv.add_argument(
        "--max-live",
        type=_positive_int,
        help="sessions kept in memory per process (default 64); older ones are evicted and "
        "rebuilt from their journals",
    )
    sv.add_argument(
        "--max-live-mb",
        type=float,
        help="megabytes of session state kept in memory per process (default 512; a session "
        "that observed an action holds its own copy of the agent's posterior); older ones are "
        "evicted like those beyond --max-live",
    )
    sv.add_argument(
        "--keep-active",
        type=float,
        help="seconds after its last request during which the budgets above do not evict a "
        "session (default: two action durations; 0: evict the least recently used whatever "
        "its age); over-budget requests are counted in /metrics",
    )
    sv.add_argument(
        "--evict-after",
        type=float,
        help="seconds without a request before a session leaves memory (default 300)",
    )
    sv.add_argument(
        "--expire-after",
        type=float,
        help="seconds without a request before the service closes a session: its observed "
        "actions archived, an unobserved one dropped (default 3600; 'inf': never)",
    )
    sv.add_argument(
        "--archive-root",
        help="ingest closed sessions into this archive instead of the config's (e.g. a copy, "
        "for a load test that must not add fake robots to the fleet's archive)",
    )
    sv.add_argument("--ssl-keyfile", help="serve HTTPS with this private key (PEM)")
    sv.add_argument("--ssl-certfile", help="and this certificate (PEM)")
    sv.set_defaults(func=cmd_serve)

    fs = sub.add_parser(
        "field-sim",
        help="simulated deployed robots that adapt over the field service",
        description="Deployed robots of the config's world and reality gap, each talking to "
        "the service only over HTTP: open a session, act / observe, close (its experience is "
        "archived). CLUSTERTE_TOKEN is sent when set.",
    )
    fs.add_argument("config")
    fs.add_argument("--url", default="http://127.0.0.1:8765")
    fs.add_argument("--robots", type=int, default=4, help="how many robots")
    fs.add_argument(
        "--concurrency", type=_positive_int, default=1, help="robots at once (default 1)"
    )
    fs.add_argument(
        "--action-seconds",
        type=float,
        default=0.0,
        help="pause after each action, as a real robot's action takes (default 0)",
    )
    fs.add_argument(
        "--retry-window",
        type=float,
        default=90.0,
        help="seconds a robot keeps retrying an unreachable service (default 90: a restart)",
    )
    fs.add_argument(
        "--cafile", help="CA certificate (PEM) to trust for an https --url with its own CA"
    )
    fs.add_argument("--method", default=HEADLINE, help=f"the robots' method (default {HEADLINE})")
    fs.add_argument("--model", default="current", help="model version or 'current'")
    fs.add_argument(
        "--first",
        type=int,
        help="index of the first robot (its situation draw; default: past every fleet robot's)",
    )
    fs.add_argument("--out", help="write every robot's steps to this Parquet file")
    fs.set_defaults(func=cmd_field_sim)

    sc = sub.add_parser(
        "schedule", help="deploy the scheduled re-clustering (cron from the config)"
    )
    sc.add_argument("config")
    sc.add_argument(
        "--serve",
        action="store_true",
        help="run the schedule in this process (no work pool or worker needed)",
    )
    sc.add_argument(
        "--work-pool", help="work pool for a served-by-worker deployment (default clusterte-pool)"
    )
    sc.set_defaults(func=cmd_schedule)

    mt = sub.add_parser(
        "methods",
        help="list the registered adaptation methods (clusterte.methods): what each needs, "
        "its report family, whether the field service serves it",
    )
    mt.add_argument("--json", action="store_true", help="print JSON instead of a table")
    mt.set_defaults(func=cmd_methods)

    v = sub.add_parser("validate-config", help="check a config and the condition files it names")
    v.add_argument("config")
    v.set_defaults(func=lambda a: print(f"{a.config}: ok ({_check_config(a.config).name})") or 0)

    d = sub.add_parser(
        "render", help="render a rollout of one policy under a condition to PNG (and GIF)"
    )
    d.add_argument(
        "condition",
        help="condition spec YAML (e.g. configs/conditions/lf_missing_ice.yaml), or a list or "
        "distribution of specs (e.g. configs/conditions/evaluation.yaml): one picture each",
    )
    d.add_argument(
        "--policy",
        type=int,
        default=0,
        help="policy index in --repertoire, or the seed of a random policy",
    )
    d.add_argument("--repertoire", help="repertoire.parquet (default: a random policy)")
    d.add_argument("--out", help="PNG path (default: <condition name>.png)")
    d.add_argument(
        "--out-dir",
        help="for a list or distribution file: one PNG per condition and a contact sheet here "
        "(default: renders/)",
    )
    d.add_argument("--config", help="use this config's sim settings (default: the library's)")
    d.add_argument("--gif", action="store_true", help="also write an animated GIF beside the PNG")
    d.set_defaults(func=cmd_render)

    a = sub.add_parser("archive", help="the experience archive: ingest, validate, stats")
    a.add_argument("action", choices=["ingest", "validate", "stats"])
    a.add_argument("file", nargs="?", help="Parquet upload (ingest / validate)")
    a.add_argument("--config", help="use the archive of this config's latest pipeline run")
    a.add_argument("--root", help="archive directory (outputs/archive/<key>)")
    a.add_argument(
        "--repertoire-id", help="repertoire content hash (default: the archive's manifest)"
    )
    a.add_argument(
        "--n-policies", type=int, help="repertoire size K (default: the archive's manifest)"
    )
    a.add_argument(
        "--repertoire",
        help="the archive's repertoire.parquet: a new archive records plausibility bounds from it",
    )
    a.set_defaults(func=cmd_archive)
    return p


def main(argv: list[str] | None = None) -> int:
    _env_defaults()
    args = build_parser().parse_args(argv)
    if args.command == "archive" and args.action in ("ingest", "validate") and not args.file:
        raise SystemExit(f"clusterte archive {args.action}: FILE is required")
    from clusterte.sim.conditions import ConfigFileError

    try:
        return int(args.func(args) or 0)
    except ConfigFileError as err:
        print(f"error: {err}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
