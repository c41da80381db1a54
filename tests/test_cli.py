"""The command line a new user meets: help generated from the config, one-line usage errors with
exit status 2, plots that compare runs without touching them. Nothing here compiles a program:
the run directories are written from evaluation records, as the trainer writes them."""

import os

import numpy as np
import pytest

import envs
import hipjax
from hipjax import cli, plot, records
from hipjax import config as config_lib
from hipjax import logging as runlog


def _main(capsys, *argv):
    try:
        code = cli.main(list(argv))
    except SystemExit as exit_:          # argparse's --help and usage errors
        code = exit_.code
    out = capsys.readouterr()
    return code, out.out, out.err


def test_help_gives_every_field_its_description_type_and_choices(capsys):
    code, text, _ = _main(capsys, "train", "--help")
    assert code == 0
    flat = " ".join(text.split())                         # argparse wraps lines
    for name, _, field, _ in config_lib.fields():
        flag = "--" + cli._SHORTCUTS.get(name, name)
        assert f"{flag} " in flat, name
        description = " ".join(field.metadata["help"].split()[:4])
        assert description and description in flat, name
        if field.metadata["choices"]:
            assert "{" + ",".join(field.metadata["choices"]) + "}" in flat, name
    assert "--steps INT" in flat and "--sac.hidden INT,..." in flat and "--hipbmdp.freeze_psi TRUE|FALSE" in flat
    assert "--hipbmdp.alpha_psi FLOAT|NONE" in flat
    assert "exit status: 0 done; 1 the run failed" in flat and "2 a usage error" in flat
    assert "(default: 20000)" in flat and "(default: 256,256)" in flat


def test_help_shows_the_presets_values(capsys):
    _, text, _ = _main(capsys, "train", "--preset", "paper", "--env", "cheetah_run_v0", "--algo", "pcgrad", "--help")
    flat = " ".join(text.split())
    paper = hipjax.Config.preset("paper", algo="pcgrad", **{"env.name": "cheetah_run_v0"})
    for flag, value in (("--steps", "1000000"), ("--seeds", "10"), ("--sac.hidden", "1024,1024"),
                        ("--env.fidelity", "dmc"), ("--update", "joint"), ("--batch_size", str(paper.batch_size))):
        segment = flat[flat.index(f"{flag} "):]
        assert f"(default: {value})" in segment[:400], flag
    assert "the defaults shown below are paper's" in flat


@pytest.mark.parametrize("argv, flag, example", [
    (("--steps", "ten"), "--steps", "e.g. --steps 20000"),
    (("--steps", "1.5"), "--steps", "e.g. --steps 20000"),
    (("--sac.hidden", "256,wide"), "--sac.hidden", "e.g. --sac.hidden 256,256"),
    (("--tensorboard", "maybe"), "--tensorboard", "e.g. --tensorboard false"),
])
def test_type_errors_are_one_line_naming_the_flag_and_an_example(capsys, argv, flag, example):
    code, _, err = _main(capsys, "train", *argv)
    assert code == cli.EXIT_USAGE
    assert len(err.strip().splitlines()) == 1, err
    assert f"argument {flag}:" in err and example in err


def test_integers_may_be_written_in_scientific_notation(capsys):
    # 1e4 is read as 10000, and the config then names the real problem.
    code, _, err = _main(capsys, "train", "--steps", "1e4", "--chunk_steps", "3000", "--out", "unused")
    assert code == cli.EXIT_USAGE
    assert err.strip() == "error: --steps: must be a multiple of chunk_steps (3000), got 10000"


def test_obs_flag_reaches_the_config_and_its_errors_name_the_flag(capsys):
    code, _, err = _main(capsys, "train", "--obs", "pixels", "--sac.encoder", "mlp", "--out", "unused")
    assert code == cli.EXIT_USAGE
    assert err.strip().startswith("error: --sac.encoder: 'mlp' cannot read env.obs='pixels'"), err
    code, _, err = _main(capsys, "train", "--obs", "pixels+state", "--out", "unused")
    assert code == cli.EXIT_USAGE and err.strip().startswith("error: --obs: 'pixels+state'"), err


def test_usage_errors_exit_2_in_one_line_and_create_nothing(capsys, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    used = tmp_path / "used"
    used.mkdir()
    (used / "config.json").write_text(hipjax.Config().to_json())
    a_file = tmp_path / "a_file"
    a_file.write_text("")
    cases = [
        (("--algo", "ppo"), "--algo: must be one of"),
        (("--env", "walker_fly"), "--env: unknown family 'walker_fly'"),
        (("--hipbmdp.model_loss", "l1"), "--hipbmdp.model_loss: must be one of ('mse', 'half_mse', 'nll')"),
        (("--resume",), "--resume needs --out DIR"),
        (("--resume", "--out", str(tmp_path / "empty")), "holds no checkpoint to continue"),
        (("--out", str(used)), "already holds a run"),
        (("--out", str(a_file)), "is a file, not a run directory"),
    ]
    for argv, message in cases:
        code, _, err = _main(capsys, "train", *argv)
        assert code == cli.EXIT_USAGE, argv
        assert message in err and len(err.strip().splitlines()) == 1, (argv, err)
    assert sorted(os.listdir(tmp_path)) == ["a_file", "used"] and os.listdir(used) == ["config.json"]


# -- plots from run directories written as the trainer writes them ------------------------------

def _fake_run(run_dir, config, returns_by_step, fewshot=False):
    """A run directory with config.json and eval.jsonl: returns_by_step {step: [S, 8]}."""
    os.makedirs(run_dir)
    with open(os.path.join(run_dir, "config.json"), "w") as f:
        f.write(config.to_json())
    split = records.evaluation_split(envs.families.get(config.env.name).values, (1, 2, 5, 6))
    log = runlog.RunLog(str(run_dir))
    for step, returns in returns_by_step.items():
        out = {"returns": np.asarray(returns, np.float32)}
        if fewshot:
            out["fewshot_returns"] = out["returns"] + 7.0
        log.write("eval", records.evaluation_record(step, out, split))
    return str(run_dir)


def test_legends_name_runs_by_the_fields_they_differ_in(tmp_path):
    base = hipjax.Config(env="walker_run_v1", steps=40_000, chunk_steps=1000)
    runs = [_fake_run(tmp_path / name, cfg, {1000: np.zeros((1, 8))}) for name, cfg in [
        ("a", hipjax.replace(base, update="per_task")), ("b", hipjax.replace(base, steps=80_000)),
        ("c", hipjax.replace(base, algo="hipbmdp", **{"hipbmdp.alpha_psi": 0.1})),
        ("d", hipjax.replace(base, algo="hipbmdp"))]]
    # α_ψ is not SAC's: left out of its legend.
    assert plot.run_labels(runs) == ["sac update=per_task", "sac update=joint",
                                     "hipbmdp α_ψ=0.1 update=joint", "hipbmdp α_ψ=default update=joint"]
    # Runs differing only in length or cadence are told apart by their directories.
    assert plot.run_labels(runs[1:2] + [_fake_run(tmp_path / "e", base, {1000: np.zeros((1, 8))})]) == [
        "sac (b)", "sac (e)"]


def _blue_pixels(path) -> int:
    import matplotlib.image

    rgb = (matplotlib.image.imread(path)[..., :3] * 255).round().astype(int)
    return int(np.sum(np.all(np.abs(rgb - [0x1F, 0x77, 0xB4]) <= 8, axis=-1)))  # the first line colour


def test_plot_compares_runs_without_touching_them(tmp_path, monkeypatch, capsys):
    monkeypatch.chdir(tmp_path)
    config = hipjax.Config(env="walker_run_v1")
    rng = np.random.default_rng(0)
    a = _fake_run(tmp_path / "runs" / "a", config, {5000: rng.uniform(0, 100, (2, 8))}, fewshot=True)  # one evaluation
    b = _fake_run(tmp_path / "runs" / "b", hipjax.replace(config, seeds=3),
                  {s: rng.uniform(0, 100, (3, 8)) for s in (5000, 10000)})
    own = os.path.join(a, "curves.png")
    with open(own, "wb") as f:
        f.write(b"the run's own figure")
    code, out, _ = _main(capsys, "plot", a, b)
    assert code == 0
    written = out.split()
    assert written == [os.path.join("plots", "a+b.png"), os.path.join("plots", "a+b_members.png")]
    assert open(own, "rb").read() == b"the run's own figure"
    assert all(_blue_pixels(p) > 20 for p in written)      # run a's one evaluation is drawn
    code, _, err = _main(capsys, "plot", a, b, "--out", own)
    assert code == cli.EXIT_USAGE and "pass --overwrite" in err
    assert open(own, "rb").read() == b"the run's own figure"
    code, _, _ = _main(capsys, "plot", a, "--out", own, "--overwrite")
    assert code == 0 and open(own, "rb").read()[:4] == b"\x89PNG"
    code, _, err = _main(capsys, "plot", str(tmp_path / "missing"))
    assert code == cli.EXIT_USAGE and "is not a directory" in err


def test_summary_prints_few_shot_and_per_member_returns_and_errors_only_with_seeds():
    config = hipjax.Config(env="walker_run_v1", seeds=1)
    split = records.evaluation_split(envs.families.get("walker_run_v1").values, (1, 2, 5, 6))
    returns = np.arange(8, dtype=np.float32)[None] * 10
    ev = records.evaluation_record(5000, {"returns": returns, "fewshot_returns": returns + 1}, split)
    text = records.summary_text(config, parameters={"total": 1234}, evaluations=[ev], timings={}, chunks=0,
                                run_dir="runs/x")
    assert "±" not in text and "mean of the one seed" in text
    assert "interpolation (D,E)" in text and "few-shot     36.0" in text     # (30 + 40) / 2 + 1
    assert "per member     A:0  B:10  C:20  D:30  E:40  F:50  G:60  H:70" in text
    assert "few-shot       A:1  B:11" in text
    ev2 = records.evaluation_record(5000, {"returns": np.stack([returns[0], returns[0] + 2])}, split)
    two = records.summary_text(hipjax.replace(config, seeds=2), parameters={"total": 1}, evaluations=[ev2],
                               timings={}, chunks=0, run_dir="runs/x")
    line = next(row for row in two.splitlines() if "interpolation (D,E)" in row)
    assert line.split()[-3:] == ["36.0", "±", "1.0"]      # seeds' 35 and 37


def test_video_and_render_bench_refuse_bad_input_in_one_line(capsys, tmp_path):
    empty = tmp_path / "empty"
    empty.mkdir()
    for argv, message in ((("video", str(tmp_path / "missing")), "is not a run directory"),
                          (("video", str(empty)), "holds no checkpoint yet"),
                          (("video", str(empty), "--episodes", "0"), "--episodes must be >= 1"),
                          (("bench", "--render", "--render_families", "walker_nope"), "unknown walker_nope"),
                          (("bench", "--render", "--render_sizes", "64,x"), "comma-separated integers")):
        code, _, err = _main(capsys, *argv)
        assert code == cli.EXIT_USAGE and message in err and len(err.strip().splitlines()) == 1, (argv, err)
    assert list(empty.iterdir()) == []   # nothing written into the directory asked about


@pytest.mark.parametrize("row_set", [[], ["--precision"], ["--render"]])
def test_bench_steps_below_one_is_an_error_for_every_row_set(capsys, row_set):
    """Each row set has its own default K (`steps or default`), which would take --steps 0 for none."""
    code, _, err = _main(capsys, "bench", "--steps", "0", *row_set)
    assert code == cli.EXIT_USAGE and "--steps must be >= 1, got 0" in err
