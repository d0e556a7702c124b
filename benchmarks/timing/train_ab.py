"""Training throughput of gt-ca2c, this tree against a git ref, alternated under the same load.

On a shared machine an absolute figure says little; running both trees one after the other,
twice, says whether a change made training slower. Each measurement is a fresh process that
imports `safecav` from its tree, runs one warm-up cycle and times `--cycles` cycles of
`Trainer.cycle()` (as benchmarks/timing/train_throughput.py does).

Run: python -m benchmarks.timing.train_ab [--ref main] [--num-envs 256] [--cycles 4] [--rounds 2]
Prints one line per measurement; nothing is written.
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
import tarfile
import tempfile
from pathlib import Path

from benchmarks.common import ROOT

MEASURE = r"""
import sys, time, torch
try:
    from safecav.algo.config import method_config
    from safecav.algo.trainer import Trainer
except ImportError:  # a ref from before safecav.algo was split
    from safecav.algo.cmaa2c import Trainer, method_config
threads, b, cycles = int(sys.argv[1]), int(sys.argv[2]), int(sys.argv[3])
torch.set_num_threads(threads)
cfg = method_config("gt-ca2c", scenario="highway", num_envs=b, total_steps=b * 16 * (cycles + 2),
                    threads=threads)
t = Trainer(cfg)
t.cycle()
t0 = time.perf_counter()
for _ in range(cycles):
    t.cycle()
print(round(cycles * 16 * b * t.env.num_agents / (time.perf_counter() - t0)))
"""


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--ref", default="main")
    ap.add_argument("--num-envs", type=int, default=256)
    ap.add_argument("--cycles", type=int, default=4)
    ap.add_argument("--rounds", type=int, default=2)
    ap.add_argument("--threads", default="1,2")
    args = ap.parse_args(argv)
    with tempfile.TemporaryDirectory() as tmp:
        archive = Path(tmp) / "ref.tar"
        subprocess.run(["git", "archive", "-o", str(archive), args.ref], cwd=ROOT, check=True)
        with tarfile.open(archive) as tar:
            tar.extractall(Path(tmp) / "ref", filter="data")
        trees = {"this tree": str(ROOT), args.ref: str(Path(tmp) / "ref")}
        print(f"load average before: {os.getloadavg()[0]:.2f}", flush=True)
        for _ in range(args.rounds):
            for name, tree in trees.items():
                for threads in args.threads.split(","):
                    out = subprocess.run(
                        [
                            sys.executable,
                            "-c",
                            MEASURE,
                            threads,
                            str(args.num_envs),
                            str(args.cycles),
                        ],
                        capture_output=True,
                        text=True,
                        cwd=tmp,
                        # the child imports safecav from its tree
                        env=dict(os.environ, PYTHONPATH=tree),
                        check=False,
                    )
                    figure = out.stdout.strip() or out.stderr.strip()[-300:]
                    print(f"{name:10s} threads {threads}: {figure} agent-steps/s", flush=True)
        print(f"load average after: {os.getloadavg()[0]:.2f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
