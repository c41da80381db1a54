"""The bench's scale rows: a sweep of n values trained in one program against n seeds (one
compile each; the per-run cost), and the same two runs on one device, sharded over two, and
pipelined on two (`pipeline`: one device steps the envs while the other updates, with the
one-step policy lag).

The devices rows run in a subprocess with XLA_FLAGS=--xla_force_host_platform_device_count=2:
host devices are threads of one CPU sharing its cores, so they measure how two device programs use
those cores against one program, not what more hardware would give. Their 1-device program is the
seeds 2 row's, whose compiled chunk the subprocess loads (`SharedChunk`) when its own lowering of
it is the same program, instead of compiling it again (~60 s of the full bench on a Zen 1)."""

from __future__ import annotations

import dataclasses
import hashlib
import json
import os
import subprocess
import sys
import tempfile
import time

import jax

from hipjax import config as config_lib
from hipjax.bench.measure import compile_chunk, program_rates, program_timer
from hipjax.bench.timing import interleaved, median
from hipjax.config import Config
from hipjax.program import Program

SWEPT = "sac.actor_lr"


def sweep_config(cfg: Config, points: int) -> Config:
    """`points` values of the actor's learning rate around the config's, one seed each."""
    values = [cfg.sac.actor_lr * 2.0 ** (i - points // 2) for i in range(points)]
    return config_lib.replace(cfg, seeds=1, sweep=f"{SWEPT}=" + ",".join(f"{v:.6g}" for v in values))


def _program_sha256(lowered) -> str:
    return hashlib.sha256(lowered.as_text().encode()).hexdigest()


@dataclasses.dataclass(frozen=True)
class SharedChunk:
    """A compiled training chunk for another process to load in place of its own compile of the
    same program: the serialised executable, and the hash of the lowered program it came from."""
    executable: bytes
    program_sha256: str

    @classmethod
    def of(cls, lowered, compiled) -> SharedChunk:
        from jax.experimental import serialize_executable

        return cls(serialize_executable.serialize(compiled)[0], _program_sha256(lowered))

    def load_if_same(self, lowered, device):
        """The executable on `device` if `lowered` is the program it was compiled from, else None."""
        if _program_sha256(lowered) != self.program_sha256:
            return None
        from jax.experimental import serialize_executable

        return serialize_executable.deserialize_and_load(self.executable, lowered.in_tree, lowered.out_tree,
                                                         execution_devices=[device])


def devices_rows(cfg: Config, repeats: int, timeout_s: float = 1800, shared: SharedChunk | None = None) -> dict:
    """{"seconds": {1: [...], 2: [...], "pipeline": [...]}, "ratios": [...], "pipeline_ratios": [...],
    ...} of a 2-run program (seeds 2) on one device, sharded over two forced host devices, and
    pipelined on two, timed in interleaved rounds in one subprocess. `shared`: the 1-device chunk
    compiled already in this process (the seeds 2 row's)."""
    env = {**os.environ, "XLA_FLAGS": (os.environ.get("XLA_FLAGS", "") +
                                       " --xla_force_host_platform_device_count=2").strip()}
    with tempfile.TemporaryDirectory(prefix="hipjax-devices-") as tmp:
        args = [cfg.to_json(), str(repeats)]
        if shared is not None:
            path = os.path.join(tmp, "chunk.bin")
            with open(path, "wb") as f:
                f.write(shared.executable)
            args += [path, shared.program_sha256]
        out = subprocess.run([sys.executable, "-m", "hipjax.bench.scale", *args],
                             env=env, capture_output=True, text=True, timeout=timeout_s)
    if out.returncode != 0:
        return {"skipped": "the devices subprocess failed: " + out.stderr.strip().splitlines()[-1]}
    return json.loads(out.stdout.strip().splitlines()[-1])


def _devices_main(config_json: str, repeats: int, shared: SharedChunk | None = None) -> None:
    from hipjax import trainer

    cfg = config_lib.replace(Config.from_dict(json.loads(config_json)), seeds=2, sweep=None)
    family = trainer.build(config_lib.replace(cfg, devices=1)).family
    plain = config_lib.replace(cfg, policy_lag=False, pipeline=False)       # the rows' baselines, unlagged
    programs = {d: Program(config_lib.replace(plain, devices=d), family) for d in (1, 2)}
    programs["pipeline"] = Program(config_lib.replace(plain, devices=1, policy_lag=True, pipeline=True,
                                                      warmup_steps=max(1, cfg.warmup_steps)), family)
    key = jax.random.PRNGKey(cfg.seed)
    timers, compiles, chunk_1 = {}, {}, "compiled here"
    for d, program in programs.items():
        state = program.init(key)
        lowered, chunk, compiles[d] = None, None, None       # no compile seconds for a loaded chunk
        if d == 1 and shared is not None:
            lowered = program.train_chunk.lower(state)
            t0 = time.perf_counter()
            try:
                chunk = shared.load_if_same(lowered, jax.devices()[0])
                chunk_1 = (f"the seeds 2 row's, loaded in {time.perf_counter() - t0:.1f} s (the same program)"
                           if chunk is not None else "compiled here: the seeds 2 row's lowered to another program")
            except Exception as e:        # an executable this jaxlib cannot load: compile it instead
                chunk_1 = f"compiled here: loading the seeds 2 row's failed ({type(e).__name__}: {e})"[:300]
        if chunk is None:
            _, chunk, compiles[d] = compile_chunk(program, state, lowered)
        timers[d], _ = program_timer(program, key, with_eval_compile=False, state=state, chunk=chunk)
        del state, lowered, chunk
    samples = interleaved(timers, repeats)
    ratios = [one / two for one, two in zip(samples[1], samples[2])]
    pipeline_ratios = [one / piped for one, piped in zip(samples[1], samples["pipeline"])]
    print(json.dumps({"runs": 2, "loop_steps": cfg.chunk_steps, "cores": os.cpu_count(), "devices": jax.device_count(),
                      "seconds": {d: s for d, s in samples.items()}, "ratios": ratios, "ratio": median(ratios),
                      "pipeline_ratios": pipeline_ratios, "pipeline_ratio": median(pipeline_ratios),
                      "rates": {d: program_rates(programs[d], samples[d])["env_steps_per_s"] for d in programs},
                      "compile_chunk_s": compiles, "chunk_1_device": chunk_1}))


if __name__ == "__main__":
    shared = None
    if len(sys.argv) > 3:
        with open(sys.argv[3], "rb") as f:
            shared = SharedChunk(f.read(), sys.argv[4])
    _devices_main(sys.argv[1], int(sys.argv[2]), shared)
