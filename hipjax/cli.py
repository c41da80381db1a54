"""`python -m hipjax train|plot|bench|video ...`; the train flags are generated from the config's fields
(`hipjax/config.py`: each `knob`'s help text, type and choices)."""

from __future__ import annotations

import argparse
import functools
import re
import shlex
import sys
import typing

from hipjax import config as config_lib
from hipjax import presets
from hipjax.config import ConfigError

EXIT_FAILURE = 1        # the run started and failed (training diverged, a crash)
EXIT_USAGE = 2          # the command cannot run as given (a flag, a value, a run directory); nothing done
EXIT_INTERRUPTED = 130  # Ctrl-C or SIGTERM
EXIT_CODES = (f"exit status: 0 done; {EXIT_FAILURE} the run failed (e.g. training diverged; the last checkpoint "
              f"is kept); {EXIT_USAGE} a usage error (bad flag or value, unknown name, run directory in use or "
              f"without a checkpoint): nothing was done; {EXIT_INTERRUPTED} interrupted (Ctrl-C, SIGTERM).")
# --env NAME is the family (--env.fidelity etc. set the rest); --obs pixels trains on frames.
_SHORTCUTS = {"env.name": "env", "env.obs": "obs"}


class _Parser(argparse.ArgumentParser):
    """Usage errors in one line (the flag, what it wants, an example) and exit status 2."""

    def error(self, message):
        self.exit(EXIT_USAGE, f"{self.prog}: error: {message} (see {self.prog} --help)\n")


def _type_name(kind) -> str:
    args = [a for a in typing.get_args(kind) if a is not type(None)]
    optional = type(None) in typing.get_args(kind)
    base = args[0] if optional else kind
    if typing.get_origin(base) is tuple:
        name = f"{typing.get_args(base)[0].__name__},..."
    else:
        name = {bool: "true|false"}.get(base, getattr(base, "__name__", str(base)))
    return name + ("|none" if optional else "")


def _parse_value(kind, text: str, *, flag: str, example):
    """`text` as a value of the type hint `kind`; an argparse error naming the flag otherwise."""
    args = [a for a in typing.get_args(kind) if a is not type(None)]
    if type(None) in typing.get_args(kind):
        if text.lower() == "none":
            return None
        kind = args[0]
    try:
        if typing.get_origin(kind) is tuple:
            return tuple(_parse_value(typing.get_args(kind)[0], t, flag=flag, example=example)
                         for t in text.replace(",", " ").split())
        if kind is bool:
            return {"1": True, "true": True, "yes": True, "on": True,
                    "0": False, "false": False, "no": False, "off": False}[text.lower()]
        if kind is int:
            value = float(text)           # 1e6 is a fine way to write a million steps
            if value != int(value):
                raise ValueError
            return int(value)
        return kind(text)
    except (KeyError, ValueError, OverflowError):
        raise argparse.ArgumentTypeError(
            f"expected {_type_name(kind)}, got {text!r} (e.g. --{flag} {example})") from None


def _example(value) -> str:
    if value is None:
        return "none"
    if isinstance(value, tuple):
        return ",".join(map(str, value))
    return str(value).lower() if isinstance(value, bool) else str(value)


def _add_train_args(p: argparse.ArgumentParser, defaults: config_lib.Config, preset: str, *,
                    resume: bool = True, helps: dict | None = None) -> None:
    p.add_argument("--preset", default=argparse.SUPPRESS, choices=presets.PRESETS,
                   help="starting values: cpu (small, the default) or paper (the original's); the defaults shown "
                        f"below are {preset}'s" + (" for this --env and --algo" if preset != "cpu" else ""))
    if resume:
        p.add_argument("--resume", action="store_true",
                       help="continue the run in --out from its latest checkpoint with its saved config; only "
                            f"{', '.join(config_lib.RESUMABLE_FIELDS[:-1])} may be changed")
    p.add_argument("--quiet", action="store_true", help="no progress bar and no start-up lines")
    groups = {}
    for name, kind, f, section in config_lib.fields():
        head = name.split(".")[0] if "." in name else "run"
        if head not in groups:
            doc = (section.__doc__ or "").strip().split("\n\n")[0].replace("\n", " ")
            groups[head] = p.add_argument_group(f"{head} ({'--' + head + '.*' if head != 'run' else 'the run'})", doc)
        flag = _SHORTCUTS.get(name, name)
        default = config_lib.get(defaults, name)
        choices = f.metadata.get("choices")
        metavar = "{" + ",".join(choices) + "}" if choices else _type_name(kind).upper()
        text = (helps or {}).get(name) or f"{f.metadata.get('help', '')} (default: {_example(default)})"
        if name == "env.name":
            import envs

            metavar, text = "FAMILY", f"{text}; known: {', '.join(envs.names())}"
        parse = functools.partial(_parse_value, kind, flag=flag, example=_example(default))
        groups[head].add_argument(f"--{flag}", dest=name, default=argparse.SUPPRESS, metavar=metavar,
                                  type=lambda text, parse=parse: parse(text), help=text.replace("%", "%%"))


def _as_flags(message: str) -> str:
    """"config field 'sac.discount'" as the flag that sets it, "--sac.discount"."""
    return re.sub(r"config field '([\w.]+)'", lambda m: "--" + _SHORTCUTS.get(m.group(1), m.group(1)), message)


def _overrides(args: argparse.Namespace) -> dict:
    names = {name for name, *_ in config_lib.fields()}
    return {k: v for k, v in vars(args).items() if k in names}


def _help_defaults(argv: list[str]) -> tuple[config_lib.Config, str]:
    """The config the help's defaults come from: --preset's, for the --env and --algo given."""
    pre = argparse.ArgumentParser(add_help=False)
    pre.add_argument("--preset", default="cpu")
    pre.add_argument("--env", dest="env.name")
    pre.add_argument("--algo")
    known, _ = pre.parse_known_args(argv)
    given = {k: v for k, v in vars(known).items() if k != "preset" and v is not None}
    try:
        return config_lib.Config.preset(known.preset, **given), known.preset
    except ConfigError:
        return config_lib.Config(), "cpu"   # the real parse reports the bad value


def _train_config(args, parser) -> config_lib.Config:
    from hipjax import trainer as train_lib

    overrides = _overrides(args)
    if args.resume:
        if "out" not in overrides:
            parser.error("--resume needs --out DIR, the run directory to continue")
        if hasattr(args, "preset"):
            print("note: --preset is ignored with --resume: the run continues with its saved config", file=sys.stderr)
        return train_lib.resume_config(overrides.pop("out"), overrides)[0]
    return config_lib.Config.preset(getattr(args, "preset", "cpu"), **overrides)


def main(argv=None) -> int:
    argv = sys.argv[1:] if argv is None else list(argv)
    defaults, preset = _help_defaults(argv)
    parser = _Parser(prog="python -m hipjax", description=__doc__, epilog=EXIT_CODES)
    sub = parser.add_subparsers(dest="command", required=True, parser_class=_Parser)
    train_p = sub.add_parser("train", help="train one algorithm on one family", epilog=EXIT_CODES,
                             usage="python -m hipjax train [--preset {cpu,paper}] [--env FAMILY] [--algo ALGO] "
                                   "[--FIELD VALUE ...] [--out DIR [--resume]] [--quiet]",
                             description="Train one algorithm on one family; writes a run directory (--out).")
    _add_train_args(train_p, defaults, preset)
    hosts = train_p.add_argument_group(
        "hosts (a multi-host run; docs/scaling.md)",
        "every process runs the same command with its own --process_id; the runs are sharded over all hosts' "
        "devices, process 0 writes the records, every host its checkpoint shards")
    hosts.add_argument("--coordinator", metavar="HOST:PORT", default=None,
                       help="process 0's address, which every process connects to (jax.distributed.initialize)")
    hosts.add_argument("--num_processes", type=int, metavar="P", default=None, help="processes in the run")
    hosts.add_argument("--process_id", type=int, metavar="I", default=None, help="this process's id, 0..P-1")
    hosts.add_argument("--distributed", action="store_true",
                       help="join a multi-host run from the cluster's environment (SLURM, Open MPI, ...: what "
                            "jax.distributed.initialize() detects) instead of the three flags above")
    plot_p = sub.add_parser("plot", help="figures comparing run directories (PNG)", epilog=EXIT_CODES,
                            description="Learning curves per split (few-shot dashed), returns per member, and the "
                                        "model error against θ adaptation, with legends naming what the runs vary.")
    plot_p.add_argument("run_dirs", nargs="+", metavar="RUN")
    plot_p.add_argument("--out", default=None,
                        help="the curves' PNG; beside it <stem>_members.png, <stem>_model_error.png and "
                             "<stem>_adaptation.png "
                             "(default: plots/<run names>.png)")
    plot_p.add_argument("--overwrite", action="store_true", help="allow replacing files inside an input run")
    bench_p = sub.add_parser("bench", epilog=EXIT_CODES,
                             usage="python -m hipjax bench [--env FAMILY] [--algo ALGO] [--FIELD VALUE ...] "
                                   "[--quick] [--no_peer] [--repeats N] [--bench_out DIR]",
                             help="time the program against its ceilings and Brax's SAC (one table, JSON + markdown "
                                  "under experiments/results/bench)")
    _add_train_args(bench_p, defaults, preset, resume=False, helps={
        "steps": "loop steps K of the program row's timed call, the bench's chunk (default 500; --quick: 250; "
                 "--precision: 200; --render: 20); the rows of n > 1 runs time K / 2n",
        "seeds": "ignored: the program row runs 1 seed, the seeds rows 1, 2, 4, 8 (n > 1 seeds at K / 2n loop steps)"})
    bench_p.add_argument("--quick", action="store_true",
                         help="2 repeats, K = 250 loop steps, seeds rows 1 and 2, no sweep or devices rows, no "
                              "evaluation compile (under 10 minutes on 2 cores)")
    bench_p.add_argument("--no_peer", action="store_true", help="skip the Brax SAC peer")
    bench_p.add_argument("--repeats", type=int, default=None,
                         help="interleaved rounds of timed calls, with the peer its timed epochs (default: 5, "
                              "--quick: 2; the seeds and sweep rows in the last 3 of them)")
    bench_p.add_argument("--render", action="store_true",
                         help="the render rows instead: frames/s per family and size, and the frame's share of a "
                              "pixel loop step (writes render.json/.md)")
    bench_p.add_argument("--conv", action="store_true",
                         help="the convolution rows instead: the pixel encoder's forward pass and gradient under "
                              "each kernel-gradient formulation, at the config's frames, update batch and "
                              "sac.precision (writes conv.json/.md, or conv-bf16.json/.md)")
    bench_p.add_argument("--precision", action="store_true",
                         help="the precision and width rows instead: products, update and program in f32 and bf16 at "
                              "widths 256 and 1024, at the original's schedule (writes precision-<env>.json/.md)")
    bench_p.add_argument("--render_families", default=None,
                         help="comma list of families for --render (default: --env's)")
    bench_p.add_argument("--render_sizes", default="64,84", help="comma list of image sizes for --render")
    bench_p.add_argument("--bench_out", default=None,
                         help="directory for <env>-<algo>.json/.md (default: experiments/results/bench)")
    video_p = sub.add_parser("video", help="a video of a run's policy, one panel per member (MP4, or GIF)",
                             epilog=EXIT_CODES,
                             description="Deterministic evaluation episodes from the run's latest checkpoint, drawn by "
                                         "MuJoCo's renderer; held-out members act zero-shot, as in the evaluation.")
    video_p.add_argument("run_dir", metavar="RUN")
    video_p.add_argument("--member", action="append", default=None,
                         help="member letter (A..H) or comma list; repeatable (default: all eight)")
    video_p.add_argument("--episodes", type=int, default=1, help="episodes per member, one after another (default: 1)")
    video_p.add_argument("--size", type=int, default=256, help="panel side in pixels (default: 256)")
    video_p.add_argument("--seed", type=int, default=0,
                         help="which trained seed acts (default: 0); in a sweep, run r: seed r %% seeds of point "
                              "r // seeds")
    video_p.add_argument("--agent_view", action="store_true",
                         help="beside each panel, hipjax's own frame at the agent's size (84x84 for state runs)")
    video_p.add_argument("--out", default=None, help="file to write, .mp4 or .gif (default: RUN/videos/...)")
    args = parser.parse_args(argv)
    try:
        return _run(args, argv, {"train": train_p, "bench": bench_p, "plot": plot_p, "video": video_p}[args.command])
    except ConfigError as err:
        print(f"error: {_as_flags(str(err))}", file=sys.stderr)
        return EXIT_USAGE
    except KeyboardInterrupt:
        return EXIT_INTERRUPTED


def _bench_render(args, config, steps, log) -> int:
    import envs
    from hipjax.bench import render as render_bench
    from hipjax.bench import suite
    from hipjax.bench.measure import steps_or_default

    families = args.render_families.split(",") if args.render_families else [config.env.name]
    unknown = [f for f in families if f not in envs.names()]
    if unknown:
        raise ConfigError(f"--render_families: unknown {', '.join(unknown)}; families are {', '.join(envs.names())}")
    try:
        sizes = tuple(int(s) for s in args.render_sizes.split(","))
    except ValueError as err:
        raise ConfigError(f"--render_sizes takes comma-separated integers, got {args.render_sizes!r}") from err
    k = steps_or_default(steps, 20)
    out_dir = args.bench_out or suite.DEFAULT_OUT
    record = render_bench.render_rows(families, sizes, k=k, repeats=args.repeats or 3, log=log,
                                      out_dir=out_dir)
    log(f"wrote {out_dir}/render.json and render.md")
    print(render_bench.markdown(record))
    return 0


def _run(args, argv, parser) -> int:
    if args.command == "train":
        from hipjax import distributed
        from hipjax import trainer as train_lib

        # Before anything touches a JAX backend (a resume's checkpoint manager does).
        distributed.initialize(args.coordinator, args.num_processes, args.process_id, auto=args.distributed)
        given = _overrides(args)
        pipeline = given.get("pipeline")
        if pipeline is None and args.resume and given.get("out"):
            pipeline = train_lib.recorded_value(given["out"], "pipeline")
        distributed.prepare_pipeline_process(bool(pipeline))
        config = _train_config(args, parser)
        if args.resume:
            from hipjax import checkpoint

            at = checkpoint.manager(config.out).latest_step()
            if at >= config.steps:
                print(f"{config.out} is at loop step {at} of {config.steps}: nothing to do; raise --steps to "
                      "train further", file=sys.stderr)
                return 0
        try:
            result = train_lib.train(config, resume=args.resume, progress=not args.quiet)
        except train_lib.TrainingDiverged as err:
            print(f"error: {err}", file=sys.stderr)
            return EXIT_FAILURE
        if distributed.is_writer():
            print(result.summary)
        return 0
    if args.command == "bench":
        from hipjax import bench

        overrides = _overrides(args)
        steps = overrides.pop("steps", None)
        config = config_lib.Config.preset(getattr(args, "preset", "cpu"), **overrides)
        command = "python -m hipjax " + " ".join(shlex.quote(a) for a in argv)
        log = (lambda _msg: None) if args.quiet else print
        if args.render:
            return _bench_render(args, config, steps, log)
        if args.precision:
            from hipjax.bench import precision as precision_bench

            precision_bench.precision_rows(config, steps=steps, repeats=args.repeats or 3, log=log,
                                           out_dir=args.bench_out or bench.DEFAULT_OUT)
            return 0
        if args.conv:
            from hipjax.bench import conv as conv_bench

            record = conv_bench.conv_rows(config, repeats=args.repeats or 3, log=log,
                                          out_dir=args.bench_out or bench.DEFAULT_OUT)
            print(conv_bench.markdown(record))
            return 0
        record = bench.run(config, steps=steps, quick=args.quick, peer=not args.no_peer, repeats=args.repeats,
                           out_dir=args.bench_out or bench.DEFAULT_OUT, command=command, log=log)
        if args.quiet:
            print(bench.text_table(record))
        return 0
    if args.command == "video":
        from hipjax import video

        members = [m for item in args.member for m in item.split(",")] if args.member else None
        video.make_video(args.run_dir, members=members, episodes=args.episodes, size=args.size, out=args.out,
                         seed=args.seed, agent_view=args.agent_view,
                         log=lambda text: print(text, file=sys.stderr, flush=True))
        return 0
    from hipjax import plot

    for path in plot.plot_runs(args.run_dirs, args.out, overwrite=args.overwrite):
        print(path)
    return 0

