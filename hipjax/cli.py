"""`python -m hipjax train|plot|bench ...`; the train flags are generated from the config dataclasses."""

from __future__ import annotations

import argparse
import dataclasses
import shlex
import sys
import typing

from hipjax import config as config_lib

_SHORTCUTS = {"env": "env.name"}  # --env NAME is the family; --env.fidelity etc. set the rest


def _parse_value(kind, text: str):
    origin = typing.get_origin(kind)
    args = [a for a in typing.get_args(kind) if a is not type(None)]
    if text.lower() == "none" and type(None) in typing.get_args(kind):
        return None
    if origin is typing.Union or origin is getattr(__import__("types"), "UnionType", None):
        return _parse_value(args[0], text)
    if origin is tuple:
        return tuple(_parse_value(args[0], t) for t in text.replace(",", " ").split())
    if kind is bool:
        if text.lower() in ("1", "true", "yes", "on"):
            return True
        if text.lower() in ("0", "false", "no", "off"):
            return False
        raise argparse.ArgumentTypeError(f"expected true/false, got {text!r}")
    return kind(text)


def _fields(cls, prefix=""):
    hints = typing.get_type_hints(cls)
    for f in dataclasses.fields(cls):
        sub = config_lib._SUBCONFIGS.get(f.name) if not prefix else None
        if sub is not None:
            yield from _fields(sub, f"{f.name}.")
        else:
            yield f"{prefix}{f.name}", hints[f.name], f


def _add_train_args(p: argparse.ArgumentParser, *, resume: bool = True, helps: dict | None = None) -> None:
    p.add_argument("--preset", default="cpu", choices=("cpu", "paper"),
                   help="starting values: cpu (small, the default) or paper (the original's)")
    if resume:
        p.add_argument("--resume", action="store_true", help="continue the latest checkpoint in --out")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    defaults = config_lib.Config()
    for name, kind, f in _fields(config_lib.Config):
        flag = next((k for k, v in _SHORTCUTS.items() if v == name), name)
        default = defaults
        for part in name.split("."):
            default = getattr(default, part)
        p.add_argument(f"--{flag}", dest=name, default=argparse.SUPPRESS, metavar=flag.split(".")[-1].upper(),
                       type=lambda t, k=kind: _parse_value(k, t),
                       help=(helps or {}).get(name, f"(default: {default!r})"))


def config_from_args(args: argparse.Namespace) -> config_lib.Config:
    overrides = {k: v for k, v in vars(args).items() if "." in k or k in {f.name for f in dataclasses.fields(config_lib.Config)}}
    return config_lib.Config.preset(args.preset, **overrides)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(prog="python -m hipjax", description=__doc__)
    sub = parser.add_subparsers(dest="command", required=True)
    train_p = sub.add_parser("train", help="train one algorithm on one family")
    _add_train_args(train_p)
    plot_p = sub.add_parser("plot", help="learning curves of one or more run directories (PNG)")
    plot_p.add_argument("run_dirs", nargs="+")
    plot_p.add_argument("--out", default=None, help="PNG path (default: <first run>/curves.png)")
    bench_p = sub.add_parser("bench", help="time the program against its ceilings and Brax's SAC (one table, "
                                           "JSON + markdown under experiments/results/bench)")
    _add_train_args(bench_p, resume=False, helps={
        "steps": "loop steps of one timed call, the bench's chunk (default: the config's chunk_steps)",
        "seeds": "ignored: the program row runs 1 seed, the seeds rows 1, 2, 4, 8"})
    bench_p.add_argument("--quick", action="store_true", help="2 repeats and seeds rows 1 and 2 only")
    bench_p.add_argument("--no_peer", action="store_true", help="skip the Brax SAC peer")
    bench_p.add_argument("--repeats", type=int, default=None, help="interleaved rounds of timed calls (default: 5, --quick: 2; the seeds rows at most 3)")
    bench_p.add_argument("--bench_out", default=None,
                         help="directory for <env>-<algo>.json/.md (default: experiments/results/bench)")
    args = parser.parse_args(argv)

    if args.command == "train":
        from hipjax import trainer as train_lib

        try:
            config = config_from_args(args)
        except ValueError as err:
            parser.error(str(err))
        try:
            result = train_lib.train(config, resume=args.resume, progress=not args.quiet)
        except (train_lib.TrainingDiverged, FileExistsError, FileNotFoundError, ValueError) as err:
            print(f"error: {err}", file=sys.stderr)
            return 1
        except KeyboardInterrupt:
            return 130
        from hipjax import plot

        plot.learning_curves([result.run_dir])
        plot.model_error_curves([result.run_dir])
        print(train_lib.summary_text(result))
        return 0
    if args.command == "bench":
        from hipjax import bench

        steps = vars(args).pop("steps", None)
        try:
            config = config_from_args(args)
        except ValueError as err:
            parser.error(str(err))
        command = "python -m hipjax " + " ".join(shlex.quote(a) for a in (sys.argv[1:] if argv is None else argv))
        log = (lambda _msg: None) if args.quiet else print
        try:
            record = bench.run(config, steps=steps, quick=args.quick, peer=not args.no_peer, repeats=args.repeats,
                               out_dir=args.bench_out or bench.DEFAULT_OUT, command=command, log=log)
        except ValueError as err:
            print(f"error: {err}", file=sys.stderr)
            return 1
        except KeyboardInterrupt:
            return 130
        if args.quiet:
            print(bench.text_table(record))
        return 0
    if args.command == "plot":
        from hipjax import plot

        for path in plot.learning_curves(args.run_dirs, args.out):
            print(path)
        error_out = args.out and args.out.replace(".png", "_model_error.png")
        for path in plot.model_error_curves(args.run_dirs, error_out):
            print(path)
        return 0
    return 2
