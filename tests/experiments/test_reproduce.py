"""The reproduction harness: jobs reused, a half-finished run resumed, only a deleted result
rerun, the Ray executor giving the local executor's tables, and bad input refused by name."""

from __future__ import annotations

import csv
import importlib.util
import json
import math
from pathlib import Path

import pytest

import safecav
from safecav.algo.config import TrainConfig
from safecav.algo.runs import METRICS_FILE
from safecav.config import ConfigError
from safecav.experiments.harness.jobs import LOG_FILE, RESULT_FILE
from safecav.experiments.harness.paper import PAPER_ROW_MATCHES, PAPER_TABLE1, PAPER_TABLE2
from safecav.experiments.harness.protocol import TEST_ROWS, build_jobs, preset_config
from safecav.experiments.harness.reproduce import claim_folder, reproduce
from safecav.experiments.stats import gap_share, wilson_interval
from safecav.experiments.train import train
from safecav.protocol import TEST_SEED_BASE

# Two cycles of 128 transitions per run, 8 test episodes of at most 2 s per cell.
TINY = {
    "train_steps": 256,
    "train_num_envs": 8,
    "test_episodes": 8,
    "test_num_envs": 8,
    "snapshot_episodes": 4,
    "env": {"horizon": 2.0},
    "methods": ("gt-ca2c", "gt-ca2c-noss"),
    "baselines": ("keep-lane",),
    "planner_episodes": None,
}
RESUMED = "train-highway-gt-ca2c-s0"


def _tiny():
    return preset_config("quick", **TINY)


def _started(root: Path) -> list[list[str]]:
    """Job ids started by each harness call, from jobs.log."""
    calls: list[list[str]] = []
    for line in (root / LOG_FILE).read_text().splitlines():
        _, event, job = line.split()[:3]
        if event == "call":
            calls.append([])
        elif event == "start":
            calls[-1].append(job)
    return calls


def _metric_rows(run: Path) -> list[dict[str, str]]:
    with (run / METRICS_FILE).open(newline="") as f:
        return list(csv.DictReader(f))


@pytest.fixture(scope="module")
def local_run(tmp_path_factory):
    """The tiny harness through 2 local processes, one training run interrupted beforehand
    after 1 of its 2 cycles (as if killed after a checkpoint)."""
    cfg = _tiny()
    out = tmp_path_factory.mktemp("local") / "out"
    claim_folder(cfg, out)
    job = next(j for j in build_jobs(cfg) if j.id == RESUMED)
    train(TrainConfig(**job.spec["config"]), out / job.folder, max_seconds=0.0, progress=False)
    assert len(_metric_rows(out / job.folder)) == 1
    report = reproduce(cfg, out, jobs=2, threads=1, echo=lambda *_: None)
    return cfg, out, report


def test_harness_tables_figures_and_protocol(local_run):
    cfg, out, report = local_run
    graph = build_jobs(cfg)
    for name in ("table1.md", "table1.csv", "table2.md", "table2.csv", "results.json"):
        assert (out / name).stat().st_size > 0
    for fig in report["figures"].values():
        assert (out / fig).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    snaps = report["snapshots"]["snapshot-intersection"]
    assert snaps["initial"] and snaps["success"]
    # Every row has a cell per policy, and no shield-less method in a paper-preset row.
    cells = {(c["row"], c["policy"]) for c in report["table2"]}
    for row in TEST_ROWS:
        assert (row.name, "gt-ca2c") in cells and (row.name, "keep-lane") in cells
        assert ((row.name, "gt-ca2c-noss") in cells) == (row.shield_preset == "safecav")
    # Each cell's interval is the Wilson interval of its episodes, read back from the jobs.
    for c in report["table2"]:
        episodes = [
            e
            for j in graph
            if j.kind == "eval" and (j.spec["row"], j.spec["policy"]) == (c["row"], c["policy"])
            for e in json.loads((out / j.folder / RESULT_FILE).read_text())["collided"]
        ]
        free = sum(not e for e in episodes)
        assert c["episodes"] == len(episodes) == cfg.test_episodes
        assert (c["collision_free_lo"], c["collision_free_hi"]) == wilson_interval(
            free, len(episodes)
        )
    # Test episodes never come from training seeds; every run's exact config is in the JSON.
    seeds = {j.spec["config"]["seed"] for j in graph if j.kind == "train"}
    for j in graph:
        if j.kind == "eval":
            assert j.spec["seed"] >= TEST_SEED_BASE and j.spec["seed"] not in seeds
    assert report["jobs"][RESUMED]["spec"]["config"]["total_steps"] == cfg.train_steps


def test_the_side_by_side_pairs_each_paper_cell_with_this_runs_cell(local_run):
    cfg, out, report = local_run
    side = report["paper_comparison"]
    t1 = {(c["scenario"], c["method"]): c for c in report["table1"]}
    t2 = {(c["row"], c["policy"]): c for c in report["table2"]}
    # Table I: one line per (scenario, method) that this run trained; none for the others.
    lines1 = [(c["row"], c["policy"]) for c in side if c["table"] == "I"]
    assert sorted(lines1) == sorted(k for k in PAPER_TABLE1 if k[1] in cfg.methods)
    # Table II: the paper's no-comm rows with the paper's shield first, then this project's;
    # the method without a shield only with this project's (it has no paper-preset row).
    lines2 = [(c["paper_row"], c["row"], c["policy"]) for c in side if c["table"] == "II"]
    expected = [
        (paper_row, row, m)
        for (paper_row, m) in PAPER_TABLE2
        if m in cfg.methods
        for row in PAPER_ROW_MATCHES[paper_row]
        if not (m == "gt-ca2c-noss" and row.endswith("-paper"))
    ]
    assert lines2 == expected
    assert ("intersection-nocomm", "intersection-nocomm-paper", "gt-ca2c") in lines2
    for c in side:
        here = t1[(c["row"], c["policy"])] if c["table"] == "I" else t2[(c["row"], c["policy"])]
        assert c["collision_free_rate"] == here["collision_free_rate"]
        assert c["mean_return"] == here["mean_return"]
        table = PAPER_TABLE1 if c["table"] == "I" else PAPER_TABLE2
        key = (c["row"], c["policy"]) if c["table"] == "I" else (c["paper_row"], c["policy"])
        assert c["paper"] == table[key]._asdict()
    text = (out / "paper_comparison.md").read_text()
    assert len(text.splitlines()) == 2 + len(side)
    assert "| II | highway-hard | gt-ca2c | 78%; 724.3 | highway-hard (safecav shield) |" in text
    assert "| II | highway-hard | gt-ca2c-noss | 0%; 108.6 | highway-hard (no shield) |" in text


def test_every_paper_row_pairs_with_test_rows_of_its_scenario_and_channel():
    rows = {r.name: r for r in TEST_ROWS}
    for paper_row, matches in PAPER_ROW_MATCHES.items():
        comm = not paper_row.endswith("-nocomm")
        scenario = paper_row.removesuffix("-nocomm")
        assert [rows[m].shield_preset for m in matches][0] == "paper" or comm
        for m in matches:
            assert (rows[m].scenario, rows[m].comm) == (scenario, comm)
    assert {k[0] for k in PAPER_TABLE2} == set(PAPER_ROW_MATCHES)


def test_half_finished_run_resumed_not_retrained(local_run):
    cfg, out, _ = local_run
    job = next(j for j in build_jobs(cfg) if j.id == RESUMED)
    result = json.loads((out / job.folder / RESULT_FILE).read_text())
    assert result["resumed_from_cycle"] == 1 and result["cycles_this_call"] == 1
    assert [int(r["cycle"]) for r in _metric_rows(out / job.folder)] == [1, 2]


def test_second_call_reruns_only_the_deleted_result(local_run):
    cfg, out, report = local_run
    graph = build_jobs(cfg)
    victim = next(j for j in graph if j.id == "eval-highway-hard-gt-ca2c-s0")
    trains = [out / j.folder / RESULT_FILE for j in graph if j.kind == "train"]
    stamps = [p.stat().st_mtime_ns for p in trains]
    (out / victim.folder / RESULT_FILE).unlink()
    again = reproduce(cfg, out, jobs=2, threads=1, echo=lambda *_: None)
    assert _started(out)[-1] == [victim.id]
    assert [p.stat().st_mtime_ns for p in trains] == stamps  # nothing trained twice
    assert again["table2"] == report["table2"]  # the rerun cell is the same
    with pytest.raises(FileExistsError):  # a finished result is never overwritten
        from safecav.experiments.harness.jobs import run_job

        run_job(victim, out, threads=1)


def test_a_result_made_with_other_settings_is_refused_not_reused(local_run, tmp_path):
    """A finished training job whose method preset has changed since (here: its zeta) is an
    error naming the job and the setting, not a stale row in the tables."""
    import shutil

    cfg, out, _ = local_run
    copy = tmp_path / "out"
    shutil.copytree(out, copy)
    job = next(j for j in build_jobs(cfg) if j.id == "train-highway-gt-ca2c-noss-s0")
    path = copy / job.folder / RESULT_FILE
    result = json.loads(path.read_text())
    result["spec"]["config"]["zeta"] = 15.0  # as if trained under the old preset
    path.write_text(json.dumps(result))
    with pytest.raises(ConfigError, match=r"train-highway-gt-ca2c-noss-s0.*config\.zeta: 15\.0"):
        reproduce(cfg, copy, jobs=1, threads=1, echo=lambda *_: None)
    assert json.loads(path.read_text())["spec"]["config"]["zeta"] == 15.0  # left as it was


def test_a_result_from_before_a_new_neutral_training_field_is_reused(local_run, tmp_path):
    """A finished training job whose saved config lacks a field that never changes a result
    (checkpoint_minutes, added after the published runs were made) or has other threads is
    reused as it is: the tables come out the same and nothing is trained again."""
    import shutil

    cfg, out, report = local_run
    copy = tmp_path / "out"
    shutil.copytree(out, copy)
    job = next(j for j in build_jobs(cfg) if j.id == "train-highway-gt-ca2c-noss-s0")
    path = copy / job.folder / RESULT_FILE
    result = json.loads(path.read_text())
    del result["spec"]["config"]["checkpoint_minutes"]
    result["spec"]["config"]["threads"] = 7
    path.write_text(json.dumps(result))
    again = reproduce(cfg, copy, jobs=1, threads=1, echo=lambda *_: None)
    assert again["table1"] == report["table1"] and again["table2"] == report["table2"]
    assert "checkpoint_minutes" not in json.loads(path.read_text())["spec"]["config"]


@pytest.mark.skipif(importlib.util.find_spec("ray") is None, reason='ray not installed (".[ray]")')
def test_ray_executor_gives_the_local_tables(local_run, tmp_path, monkeypatch):
    import ray

    cfg, out, report = local_run
    # Ray starts its workers at niceness 15: beside the suite's other pytest worker they got a
    # sliver of a core (196 s for this test on 2 workers, 18 s in one process).
    monkeypatch.setenv("RAY_worker_niceness", "0")
    ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False)
    try:
        remote = reproduce(cfg, tmp_path / "ray", ray="auto", threads=1, echo=lambda *_: None)
    finally:
        ray.shutdown()
    assert remote["table2"] == report["table2"]
    # The local run's resumed training equals Ray's uninterrupted one (resume is exact).
    assert remote["table1"] == report["table1"]
    for name in ("table1.csv", "table2.csv"):
        assert (tmp_path / "ray" / name).read_text() == (out / name).read_text()
    job = next(j for j in build_jobs(cfg) if j.id == RESUMED)
    assert (tmp_path / "ray" / job.folder / "checkpoint.pt").exists()


def test_bad_input_names_the_field(local_run, tmp_path, capsys):
    from safecav.experiments.cli import main

    cfg, out, _ = local_run
    with pytest.raises(ConfigError, match="preset"):
        preset_config("fast")
    with pytest.raises(ConfigError, match="jobs"):
        reproduce(cfg, tmp_path / "a", jobs=0)
    with pytest.raises(ConfigError, match="jobs"):
        reproduce(cfg, tmp_path / "a", jobs=2, ray="auto")
    with pytest.raises(ConfigError, match="test_episodes"):
        reproduce(preset_config("quick", **{**TINY, "test_episodes": 9}), out, jobs=1)
    with pytest.raises(ConfigError, match="test_episod"):
        preset_config("quick", test_episods=5)
    (tmp_path / "b").mkdir()
    (tmp_path / "b" / "notes.txt").write_text("mine")
    with pytest.raises(ConfigError, match="not empty"):
        reproduce(cfg, tmp_path / "b", jobs=1)
    assert (tmp_path / "b" / "notes.txt").read_text() == "mine"
    assert main(["reproduce", "--jobs", "0", "--out", str(tmp_path / "c")]) == 2
    assert "jobs" in capsys.readouterr().err
    assert main(["reproduce", "--preset", "fast", "--out", str(tmp_path / "c")]) == 2
    assert "preset" in capsys.readouterr().err


def test_validation_chooses_the_tested_checkpoint_on_request():
    """checkpoint="validation": every run validates a tenth of its cycles apart and the cells
    of trained policies drive best.pt; by default the specs are as before (no such key)."""
    default = build_jobs(preset_config("quick"))
    assert all("checkpoint" not in j.spec for j in default if j.kind == "eval")
    assert all(j.spec["config"]["validate_every"] == 0 for j in default if j.kind == "train")
    graph = build_jobs(preset_config("quick", checkpoint="validation", validation_episodes=50))
    trains = [j.spec["config"] for j in graph if j.kind == "train"]
    cycles = [c["total_steps"] // (c["rollout_steps"] * c["num_envs"]) for c in trains]
    assert all(
        (c["validate_every"], c["validate_episodes"]) == (n // 10, 50)
        for c, n in zip(trains, cycles, strict=True)
    )
    assert {n // 10 for n in cycles} == {10, 5}  # 100 cycles of 16 steps, 50 of 32 (gt-cppo)
    evals = [j.spec for j in graph if j.kind == "eval"]
    assert all(s.get("checkpoint") == ("best.pt" if s["run"] else None) for s in evals)
    with pytest.raises(ConfigError, match="checkpoint: one of last, validation"):
        preset_config("quick", checkpoint="best")


def test_the_planner_runs_on_the_first_episodes_of_its_rows():
    """The presets test the planner on the two main rows only, on the first episodes of their
    cells; as a baseline of other rows and sizes on request, and bad settings refused by name."""
    for preset, episodes in (("quick", 10), ("paper", 50)):
        cfg = preset_config(preset)
        planned = [j.spec for j in build_jobs(cfg) if j.spec.get("policy") == "planner"]
        assert {s["row"] for s in planned} == {"intersection", "highway"}
        assert len(planned) == 2 * cfg.seeds
        assert all(s["episodes"] == s["num_envs"] == episodes for s in planned)
        assert all(s["shield"] == "mask" and s["seed"] >= TEST_SEED_BASE for s in planned)
    cfg = preset_config("quick", planner_rows=[r.name for r in TEST_ROWS], planner_episodes=None)
    planned = [j for j in build_jobs(cfg) if j.kind == "eval" and j.spec["policy"] == "planner"]
    assert len(planned) == len(TEST_ROWS)
    assert all(j.spec["episodes"] == cfg.test_episodes for j in planned)
    without = {j.id for j in build_jobs(preset_config("quick", baselines=["idm-mobil"]))}
    assert not any("planner" in job_id for job_id in without)
    with pytest.raises(ConfigError, match="baselines: a subset of .*planner, got \\['oracle'\\]"):
        preset_config("quick", baselines=["oracle"])
    with pytest.raises(
        ConfigError, match="planner_rows: a subset of intersection, .*, got \\['hw'\\]"
    ):
        preset_config("quick", planner_rows=["hw"])
    with pytest.raises(ConfigError, match=r"planner_episodes: null or an integer in \[1, 100\]"):
        preset_config("quick", planner_episodes=101)


def test_first_episodes_are_the_first_lanes_first_episodes():
    """`first_episodes` finds episode 0 of the first lanes in a bigger cell's returns, and
    those are the very episodes of a cell with that many lanes (the simulator's random numbers
    are keyed by lane and episode, not by the batch): the planner's pairing holds."""
    from safecav.experiments.evaluate import run_episodes
    from safecav.experiments.harness.tables import first_episodes
    from safecav.policies import make_policy

    assert first_episodes(8, 8, 3) == [0, 1, 2]
    assert first_episodes(16, 8, 3) == [0, 2, 4]
    assert first_episodes(10, 4, 4) == [0, 3, 6, 8]  # lanes run 3, 3, 2, 2 episodes

    def cell(episodes: int, lanes: int) -> list[float]:
        env = safecav.make(
            "highway", num_envs=lanes, seed=TEST_SEED_BASE, shield="mask", horizon=2.0
        )
        result = run_episodes(env, make_policy("idm-mobil", env, TEST_SEED_BASE), episodes)
        return result.returns.tolist()

    big, small = cell(10, 4), cell(3, 3)
    assert [big[i] for i in first_episodes(10, 4, 3)] == small
    assert big[1] != small[1]  # a lane's second episode is another one


def test_gap_share_is_zero_at_the_baseline_one_at_the_ceiling_and_nan_without_a_gap():
    assert gap_share(3000.0, 3000.0, 3200.0) == 0.0
    assert gap_share(3200.0, 3000.0, 3200.0) == 1.0
    assert gap_share(3050.0, 3000.0, 3200.0) == 0.25
    assert gap_share(2900.0, 3000.0, 3200.0) == -0.5  # below the baseline: negative
    assert math.isnan(gap_share(3100.0, 3000.0, 3000.0))


def test_the_ceiling_pairs_every_policy_with_the_planner(local_run, tmp_path):
    """The planner and IDM-MOBIL added to a finished harness folder: only their cells run,
    the planner's on the first 2 episodes of the highway row, and the ceiling table gives each
    policy's mean return on exactly those episodes and its share of the gap."""
    import shutil

    from safecav.experiments.harness.tables import first_episodes

    _, out, report = local_run
    copy = tmp_path / "out"
    shutil.copytree(out, copy)
    added = {
        "baselines": ["keep-lane", "idm-mobil", "planner"],
        "planner_rows": ["highway"],
        "planner_episodes": 2,
    }
    saved = json.loads((copy / "reproduce.json").read_text())
    (copy / "reproduce.json").write_text(json.dumps({**saved, **added}))
    cfg = preset_config("quick", **{**TINY, **added})
    again = reproduce(cfg, copy, jobs=1, threads=1, echo=lambda *_: None)
    started = _started(copy)[-1]
    assert sorted(j for j in started if "planner" in j) == ["eval-highway-planner-t0"]
    assert all("idm-mobil" in j or "planner" in j for j in started)
    cells = {(c["row"], c["policy"]): c for c in again["table2"]}
    for c in report["table2"]:
        assert cells[c["row"], c["policy"]] == c
    assert cells["highway", "planner"]["episodes"] == 2
    ceiling = {c["policy"]: c for c in again["ceiling"]}
    assert {c["row"] for c in again["ceiling"]} == {"highway"}
    assert set(ceiling) == {*cfg.methods, *cfg.baselines}
    planner = json.loads((copy / "evals/highway/planner-t0/result.json").read_text())
    for policy, c in ceiling.items():
        folder = f"{policy}-s0" if policy in cfg.methods else f"{policy}-t0"
        returns = json.loads((copy / "evals/highway" / folder / "result.json").read_text())
        paired = [returns["returns"][i] for i in first_episodes(8, 8, 2)]
        assert c["episodes"] == 2 and c["mean_return"] == pytest.approx(sum(paired) / 2)
        assert c["planner_return"] == pytest.approx(sum(planner["returns"]) / 2)
    if ceiling["planner"]["planner_return"] != ceiling["idm-mobil"]["mean_return"]:
        assert ceiling["planner"]["share_of_gap"] == pytest.approx(1.0)
        assert ceiling["idm-mobil"]["share_of_gap"] == pytest.approx(0.0)
    assert (copy / "ceiling.md").read_text().count("| highway |") == len(ceiling)
    # the planner's time per episode is its own in the paper preset's budget, not IDM-MOBIL's
    rates = again["measured_rates"]["test_seconds_per_episode"]
    assert rates["highway@planner"] > rates["highway@idm-mobil"] > 0


def test_train_overrides_reach_only_their_scenarios_runs():
    cfg = preset_config("quick", train_overrides={"highway": {"num_envs": 16, "lr": 1e-3}})
    configs = {j.id: j.spec["config"] for j in build_jobs(cfg) if j.kind == "train"}
    assert configs and all(
        (c["num_envs"], c["lr"]) == ((16, 1e-3) if c["scenario"] == "highway" else (64, 3e-4))
        for c in configs.values()
    )
    for bad, field in [
        ({"hw": {"lr": 1e-3}}, "train_overrides"),
        ({"highway": {"seed": 3}}, r"train_overrides\.highway.*seed"),
        ({"highway": {"num_env": 3}}, r"train_overrides\.highway.*num_env"),
        ({"highway": 5}, r"train_overrides\.highway"),
    ]:
        with pytest.raises(ConfigError, match=field):
            preset_config("quick", train_overrides=bad)


def test_a_folder_from_before_a_new_harness_key_is_continued(local_run, tmp_path):
    """A folder whose reproduce.json lacks a key added to the harness since was made with that
    key's default: it is continued, and refused once the key is set to something else."""
    import shutil

    cfg, out, report = local_run
    copy = tmp_path / "out"
    shutil.copytree(out, copy)
    saved = json.loads((copy / "reproduce.json").read_text())
    del saved["train_overrides"]
    (copy / "reproduce.json").write_text(json.dumps(saved))
    again = reproduce(cfg, copy, jobs=1, threads=1, echo=lambda *_: None)
    assert again["table2"] == report["table2"]
    other = preset_config("quick", **{**TINY, "train_overrides": {"highway": {"lr": 1e-3}}})
    with pytest.raises(ConfigError, match="train_overrides"):
        reproduce(other, copy, jobs=1, threads=1, echo=lambda *_: None)


def test_sampled_rows_sample_the_trained_policy(local_run, tmp_path):
    """sampled=true adds a "(sampled)" row per method to Table II, from the same runs (none is
    retrained) driven by sampling over the safe set; the greedy rows stay as they were."""
    import shutil

    cfg, out, report = local_run
    copy = tmp_path / "out"
    shutil.copytree(out, copy)
    saved = json.loads((copy / "reproduce.json").read_text())
    saved["sampled"] = True
    (copy / "reproduce.json").write_text(json.dumps(saved))
    sampled_cfg = preset_config("quick", **{**TINY, "sampled": True})
    again = reproduce(sampled_cfg, copy, jobs=1, threads=1, echo=lambda *_: None)
    started = _started(copy)[-1]
    assert started and all(job.startswith("eval-") and "-sampled-" in job for job in started)
    cells = {(c["row"], c["policy"]): c for c in again["table2"]}
    for c in report["table2"]:
        assert cells[c["row"], c["policy"]] == c
    for method in cfg.methods:
        assert (TEST_ROWS[0].name, f"{method} (sampled)") in cells
    differ = [
        (row, m)
        for (row, m) in cells
        if m.endswith("(sampled)")
        and cells[row, m]["mean_return"] != cells[row, m.removesuffix(" (sampled)")]["mean_return"]
    ]
    assert differ  # sampling is not the greedy policy


def test_paper_preset_follows_the_protocol():
    cfg = preset_config("paper")
    graph = build_jobs(cfg)
    assert len({j.id for j in graph}) == len(graph) and len({j.folder for j in graph}) == len(graph)
    trains = [j for j in graph if j.kind == "train"]
    assert "gt-cppo" in cfg.methods and cfg.seeds == 3
    assert len(trains) == len(cfg.methods) * 2 * cfg.seeds
    assert all(j.spec["config"]["validate_every"] > 0 for j in trains)
    evals = [j for j in graph if j.kind == "eval"]
    assert all(j.spec["episodes"] >= 500 for j in evals if j.spec["policy"] != "planner")
    learned = [j.spec for j in evals if j.spec["run"] and not j.spec.get("third_party")]
    assert all(s["checkpoint"] == "best.pt" for s in learned)
    # BenchMARL's MAPPO and IPPO join as rows, trained with the same budget and seeds
    assert cfg.third_party == ("mappo", "ippo")
    third = [j for j in graph if j.kind == "call" and j.id.startswith("train-")]
    assert len(third) == 2 * 2 * cfg.seeds
    assert all(j.spec["args"]["frames"] == cfg.train_steps for j in third)
    assert {s.get("greedy", True) for s in learned} == {True, False}
    assert build_jobs(cfg) == graph  # deterministic ids, folders and specs


class _InlineExecutor:
    """Runs a job the moment it is submitted (one slot), recording the order."""

    slots = 1

    def __init__(self):
        self.order: list[str] = []

    def submit(self, job):
        self.order.append(job.id)
        return job.id

    def wait(self, handles):
        return handles

    @staticmethod
    def result(handle):
        return {"seconds": 0.0}

    def close(self):
        pass


def test_a_finished_run_is_evaluated_before_the_next_run_trains(tmp_path):
    from safecav.experiments.harness.jobs import Job, run_graph

    graph = [
        Job("train-a", "train", "runs/a", {}),
        Job("train-b", "train", "runs/b", {}),
        Job("eval-a", "eval", "evals/a", {}, ("train-a",), ("runs/a",)),
        Job("eval-b", "eval", "evals/b", {}, ("train-b",), ("runs/b",)),
        Job("eval-baseline", "eval", "evals/c", {}),
    ]
    executor = _InlineExecutor()
    run_graph(graph, tmp_path, executor, echo=lambda _: None)
    assert executor.order == ["eval-baseline", "train-a", "eval-a", "train-b", "eval-b"]


def test_third_party_rows_are_tested_on_the_same_cells(local_run, tmp_path):
    """third_party=["mappo"] on a finished harness folder: BenchMARL's MAPPO is trained per
    scenario and seed with the harness's budget and tested in every Table II row whose
    scenario it can drive (not highway-hard: other vehicle and agent counts), on the same
    held-out episodes as the rest; nothing else reruns."""
    import shutil

    pytest.importorskip("benchmarl")
    _, out, report = local_run
    copy = tmp_path / "out"
    shutil.copytree(out, copy)
    saved = json.loads((copy / "reproduce.json").read_text())
    saved["third_party"] = ["mappo"]
    (copy / "reproduce.json").write_text(json.dumps(saved))
    cfg = preset_config("quick", **{**TINY, "third_party": ("mappo",)})
    again = reproduce(cfg, copy, jobs=1, threads=1, echo=lambda *_: None)
    started = _started(copy)[-1]
    assert started and all("-mappo-" in job for job in started)
    cells = {(c["row"], c["policy"]): c for c in again["table2"]}
    for c in report["table2"]:
        assert cells[c["row"], c["policy"]] == c
    name = "mappo (BenchMARL)"
    tested = {row for row, policy in cells if policy == name}
    assert tested == {r.name for r in TEST_ROWS if not r.scenario.startswith("highway-hard")}
    for row in tested:
        mappo, keep = cells[row, name], cells[row, "keep-lane"]
        assert mappo["episodes"] == keep["episodes"] == cfg.test_episodes
        assert mappo["shield"] == "mask"
    run = copy / "runs" / "highway-mappo-s0"
    assert (run / "policy.pt").exists() and (run / "third_party.json").exists()
    with pytest.raises(ConfigError, match="third_party"):
        preset_config("quick", third_party=["qmix"])


def test_partial_tables_show_the_finished_cells_and_run_nothing(local_run, tmp_path, capsys):
    """`--partial` on a harness folder not finished: Table II and the ceiling of the cells
    finished so far, in partial/, with nothing run and the folder's own tables untouched."""
    import shutil

    from safecav.experiments.cli import main
    from safecav.experiments.harness.reproduce import write_partial

    _, out, report = local_run
    copy = tmp_path / "out"
    shutil.copytree(out, copy)
    added = {"baselines": ["keep-lane", "idm-mobil", "planner"], "planner_rows": ["highway"],
             "planner_episodes": 2}  # fmt: skip
    saved = json.loads((copy / "reproduce.json").read_text())
    (copy / "reproduce.json").write_text(json.dumps({**saved, **added}))
    cfg = preset_config("quick", **{**TINY, **added})
    full = reproduce(cfg, copy, jobs=1, threads=1, echo=lambda *_: None)
    assert full["ceiling"]  # finished, the highway row has a ceiling
    for cell in ("gt-ca2c-s0", "idm-mobil-t0"):  # as if not run yet
        (copy / "evals/highway" / cell / RESULT_FILE).unlink()
    log, table = (copy / LOG_FILE).read_text(), (copy / "table2.md").read_text()
    results = sorted(copy.rglob(RESULT_FILE))

    part = write_partial(cfg, copy)
    assert part["finished"] == part["jobs"] - 2 == len(results)
    cells = {(c["row"], c["policy"]): c for c in part["table2"]}
    expected = {(c["row"], c["policy"]): c for c in full["table2"]}
    del expected["highway", "gt-ca2c"], expected["highway", "idm-mobil"]
    assert cells == expected
    assert part["ceiling"] == []  # the highway row's IDM-MOBIL cell is missing: no ceiling yet
    assert (copy / "partial/table2.md").read_text().count("| highway |") == sum(
        row == "highway" for row, _ in expected
    )
    assert (copy / LOG_FILE).read_text() == log and (copy / "table2.md").read_text() == table
    assert sorted(copy.rglob(RESULT_FILE)) == results  # nothing ran

    with pytest.raises(ConfigError, match="holds no harness run"):
        write_partial(cfg, tmp_path / "elsewhere")
    assert main(["reproduce", "--out", str(copy), "--partial", "--jobs", "2"]) == 2
    assert "--jobs: --partial runs nothing" in capsys.readouterr().err
