"""One protocol for every method: the registry, shared stages, and the comparison end to end."""
from __future__ import annotations

import pytest

from dnact_rl.compare import (METHODS, TASK_AGNOSTIC_DEMOS, CompareError, compare_methods, method_config, method_stage_keys,
                               resolve_methods)
from dnact_rl.config import make_config

SUITE = ("DNAct-SlideBlock-v0", "DNAct-LiftCylinder-v0", "DNAct-PutInBowl-v0")


def test_every_method_makes_a_valid_config_of_every_preset():
    for preset in ("smoke", "tiny", "paper"):
        cfg = make_config(preset)
        for spec in METHODS.values():
            train_cfg, eval_cfg = method_config(cfg, spec, tasks=SUITE[:1], suite=SUITE)
            for k, v in {**spec.overrides, **spec.inference_overrides}.items():
                section, field = k.split(".")
                assert getattr(getattr(eval_cfg, section), field) == v


def test_every_method_is_its_own_experiment():
    """No two methods train and evaluate the same thing, and each has its own results folder."""
    from dnact_rl.pipeline import method_name, stage_key

    cfg = make_config("smoke")
    seen: dict[tuple, str] = {}
    folders: dict[str, str] = {}
    for name, spec in METHODS.items():
        assert spec.name == name and spec.label
        assert spec.paper_success is None or 0 < spec.paper_success < 100
        _, eval_cfg = method_config(cfg, spec, tasks=SUITE[:1], suite=SUITE)
        experiment = (stage_key(eval_cfg, "evaluate"),)
        assert experiment not in seen, f"{name} evaluates the same configuration as {seen.get(experiment)}"
        seen[experiment] = name
        assert method_name(eval_cfg) not in folders, f"{name} and {folders.get(method_name(eval_cfg))} share a folder name"
        folders[method_name(eval_cfg)] = name
    assert "dnact" in METHODS and method_name(method_config(cfg, METHODS["dnact"], SUITE[:1], SUITE)[1]) == "dnact"


def test_task_agnostic_pretraining_uses_only_other_tasks():
    cfg = make_config("smoke")
    train_cfg, _ = method_config(cfg, METHODS["task-agnostic"], tasks=SUITE[:1], suite=SUITE)
    assert train_cfg.pretrain.tasks == SUITE[1:]
    with pytest.raises(CompareError, match="strict subset"):
        method_config(cfg, METHODS["task-agnostic"], tasks=SUITE, suite=SUITE)


def test_task_agnostic_pretrains_on_the_five_suite_tasks_outside_the_papers_ten():
    """The paper's DNAct*: the 3D encoder pretrained on five tasks that are neither trained nor evaluated on (no
    generalization variant among them)."""
    import envs
    from dnact_rl.config import PAPER_TASKS

    for preset in ("paper-tasks", "paper"):
        train_cfg, _ = method_config(make_config(preset), METHODS["task-agnostic"])
        assert train_cfg.demos.tasks == PAPER_TASKS
        assert train_cfg.pretrain.tasks == ("DNAct-LiftCylinder-v0", "DNAct-OpenDoor-v0", "DNAct-PushButton-v0",
                                            "DNAct-PutInBowl-v0", "DNAct-StackBlocks-v0")
        assert set(train_cfg.pretrain.tasks) <= set(envs.list_tasks()) - set(PAPER_TASKS)
        assert train_cfg.pretrain.demos_per_task == TASK_AGNOSTIC_DEMOS == 50  # the paper's DNAct*: fifty demos each


def test_resolve_methods_rejects_unknown_names():
    assert [m.name for m in resolve_methods("dnact, lfs")] == ["dnact", "lfs"]
    assert len(resolve_methods(None)) == len(METHODS)
    with pytest.raises(CompareError, match="unknown method"):
        resolve_methods(["dnact", "perfect"])
    with pytest.raises(CompareError, match="twice"):
        resolve_methods("lfs,lfs")


def test_methods_share_exactly_the_stages_their_configs_share():
    cfg = make_config("smoke")
    k = {m: method_stage_keys(cfg, m, tasks=SUITE[:1], suite=SUITE) for m in METHODS}
    # the same demos for every method, task-agnostic's too: its pretraining tasks' demos are a stage of their own
    assert len({v["collect"] for v in k.values()}) == 1
    assert k["task-agnostic"]["pretrain_collect"] and all(v["pretrain_collect"] is None for m, v in k.items() if m != "task-agnostic")
    # training flags only: the pretrained encoder is shared, training is not
    assert k["no-diffusion"]["pretrain"] == k["dnact"]["pretrain"] and k["no-diffusion"]["train"] != k["dnact"]["train"]
    # an inference-time switch shares the trained weights too
    assert k["actions-from-diffusion"]["train"] == k["dnact"]["train"]
    # another feature extractor: new features and encoder, same demos
    assert k["dinov2"]["features"] != k["dnact"]["features"] and k["dinov2"]["pretrain"] != k["dnact"]["pretrain"]
    # learning from scratch skips pretraining (and its features); task-agnostic pretrains on its own demos
    assert k["lfs"]["pretrain"] is None and k["lfs"]["features"] is None
    assert k["task-agnostic"]["pretrain"] != k["dnact"]["pretrain"]
    # one policy per evaluation seed
    assert method_stage_keys(cfg, "dnact", SUITE[:1], SUITE, seed=1)["train"] != method_stage_keys(cfg, "dnact", SUITE[:1], SUITE, seed=0)["train"]


def test_task_agnostic_pretraining_is_one_config_whichever_path_runs_it():
    """`dnact compare --methods task-agnostic` and `dnact pipeline --pretrain-tasks <the other tasks>` run the same
    stages, and their training demos are DNAct's."""
    from dnact_rl import pipeline
    from flows.dnact_pipeline import pipeline_config

    cfg = make_config("smoke")
    compared = method_stage_keys(cfg, "task-agnostic", tasks=SUITE[:1], suite=SUITE)
    via_flag = pipeline.method_stage_keys(pipeline_config("smoke", list(SUITE[:1]), pretrain_tasks=list(SUITE[1:]),
                                                          overrides={"pretrain.demos_per_task": TASK_AGNOSTIC_DEMOS}))
    assert compared == via_flag
    assert via_flag["collect"] == pipeline.method_stage_keys(pipeline_config("smoke", list(SUITE[:1])))["collect"]


def test_a_method_and_the_cli_flag_of_the_same_ablation_are_one_config():
    """`dnact compare --methods no-diffusion` and `dnact pipeline --no-diffusion` train the same config (one train
    stage, not two that differ by a redundant loss weight); the same for LfS."""
    from dnact_rl.overrides import ablation_overrides
    from dnact_rl.pipeline import stage_key
    from flows.dnact_pipeline import pipeline_config

    cfg = make_config("smoke")
    for method, flag in (("no-diffusion", "no_diffusion"), ("lfs", "lfs")):
        assert dict(METHODS[method].overrides) == ablation_overrides({flag: True})
        via_flag = pipeline_config("smoke", overrides=ablation_overrides({flag: True}))
        assert stage_key(cfg.replace(**METHODS[method].overrides), "train") == stage_key(via_flag, "train"), method
    assert dict(METHODS["actions-from-diffusion"].inference_overrides) == ablation_overrides({"actions_from_diffusion": True})


def test_a_method_has_one_name_its_folders_model_flag_and_the_command_line_use():
    """One definition per method: a method's name is the name its stage folders and registered model get
    (pipeline.method_name), an ablation flag names the method of the same overrides, and `dnact compare --help`
    lists exactly the methods there are."""
    from dnact_rl.cli import build_parser
    from dnact_rl.cli.compare import METHOD_NAMES
    from dnact_rl.overrides import ABLATIONS
    from dnact_rl.pipeline import method_name

    cfg = make_config("smoke")
    for name, spec in METHODS.items():
        assert method_name(method_config(cfg, spec, tasks=SUITE[:1], suite=SUITE)[1]) == name
    for a in ABLATIONS:
        spec = METHODS[a.flag.lstrip("-")]
        assert {**spec.overrides, **spec.inference_overrides} == {a.key: a.value}
    assert METHOD_NAMES == tuple(METHODS)
    import argparse

    commands = next(a for a in build_parser()._actions if isinstance(a, argparse._SubParsersAction))
    assert f"({', '.join(METHODS)})" in commands.choices["compare"].description
    with pytest.raises(CompareError, match="unknown method"):
        resolve_methods("diffusion-actions")  # not a second name of actions-from-diffusion


def test_the_units_of_a_base_config_are_its_training_seeds():
    """A unit per training seed, training with train.seed = s and playing evaluation seed s; a preset that trains
    one policy on its one seed is its own unit; one policy for several evaluation seeds is one unit."""
    from dnact_rl.compare import seed_unit_config, unit_configs

    paper = make_config("paper")  # eval.train_per_seed, seeds 0, 1, 2
    units = unit_configs(paper)
    assert list(units) == [0, 1, 2]
    for s, u in units.items():
        assert u.train.seed == s and u.eval.seeds == (s,) and not u.eval.train_per_seed
    paper_tasks = make_config("paper-tasks")  # one policy, seed 0
    assert unit_configs(paper_tasks) == {0: paper_tasks} and seed_unit_config(paper_tasks, 0) == paper_tasks
    three = unit_configs(paper_tasks, [0, 1, 2])
    assert list(three) == [0, 1, 2] and three[0] == paper_tasks and three[2].train.seed == 2
    pooled = paper_tasks.replace(**{"eval.seeds": (0, 1)})  # one policy playing two evaluation seeds
    assert unit_configs(pooled) == {0: pooled}
    for bad in ([], [1, 1], [-1]):
        with pytest.raises(CompareError, match="distinct ints"):
            unit_configs(paper_tasks, bad)


def test_compare_reuses_the_main_jobs_stages_and_new_seeds_share_everything_up_to_training():
    """`dnact compare --preset paper-tasks` runs DNAct's unit of seed 0 with exactly the stages of the main job
    (`dnact pipeline --preset paper-tasks`), whatever --train-seeds adds; another seed shares the demos, features
    and encoder and trains and evaluates on its own."""
    from dnact_rl import pipeline
    from flows.dnact_pipeline import pipeline_config

    cfg = make_config("paper-tasks")
    main_job = pipeline.method_stage_keys(pipeline_config("paper-tasks"))
    assert method_stage_keys(cfg, "dnact") == method_stage_keys(cfg, "dnact", seed=0) == main_job
    one = method_stage_keys(cfg, "dnact", seed=1)
    assert all(one[s] == main_job[s] for s in ("collect", "features", "pretrain"))
    assert one["train"] != main_job["train"] and one["evaluate"] != main_job["evaluate"]
    lfs = pipeline.method_stage_keys(pipeline_config("paper-tasks", lfs=True))
    assert method_stage_keys(cfg, "lfs", seed=0) == lfs


def _finished_evaluate_stage(workdir, cfg, method, seed, tasks, **info):
    """The evaluate stage folder of (method, seed)'s unit of ``cfg`` with its manifest, as the stage runner leaves it."""
    from dnact_rl.compare import seed_unit_config
    from dnact_rl.pipeline import stage_calls, write_manifest

    train_cfg, _ = method_config(seed_unit_config(cfg, seed), METHODS[method], tasks, SUITE)
    call = stage_calls(train_cfg, workdir, inference_overrides=METHODS[method].inference_overrides)["evaluate"][0]
    call.folder.mkdir(parents=True)
    (call.folder / "evaluation.json").write_text("{}")
    write_manifest(call.folder, "evaluate", call.key, {"evaluation": call.folder / "evaluation.json"},
                   info={"train_dirs": {str(seed): "t"}, **info})
    return call.folder


def test_finished_units_are_the_valid_evaluate_stages_of_the_base_config_whatever_call_made_them(tmp_path):
    from dnact_rl.compare import finished_units

    cfg = make_config("smoke", **{"demos.tasks": SUITE[:1]})
    tasks = list(SUITE[:1])
    lfs0 = _finished_evaluate_stage(tmp_path, cfg, "lfs", 0, tasks)
    dnact2 = _finished_evaluate_stage(tmp_path, cfg, "dnact", 2, tasks)  # a seed only an earlier call asked for
    _finished_evaluate_stage(tmp_path, cfg.replace(**{"train.lr": 0.5}), "no-diffusion", 7, tasks)  # another config
    changed = _finished_evaluate_stage(tmp_path, cfg, "actions-from-diffusion", 0, tasks)
    (changed / "evaluation.json").write_text('{"edited": 1}')  # its output changed since: not finished
    found = finished_units(cfg, tmp_path, tasks=tasks, suite=SUITE)
    assert found == {"dnact": {2: dnact2}, "lfs": {0: lfs0}}
    # the methods come in METHODS order, and a unit asked for but not made is not there
    assert list(found) == ["dnact", "lfs"]
    assert finished_units(cfg, tmp_path, tasks=tasks, seeds=[5], suite=SUITE) == found
    # a config that pools several evaluation seeds into one policy has only its own unit
    assert finished_units(cfg.replace(**{"eval.seeds": (0, 2)}), tmp_path, tasks=tasks, suite=SUITE) == {}


def _result(seed_successes: dict[int, list[bool]], tasks=("A", "B"), split="test"):
    from dnact_rl.evaluation import EvalResult
    from dnact_rl.evaluation.results import EpisodeOutcome

    episodes = [EpisodeOutcome(task=tasks[i % len(tasks)], variation=0, seed=s, episode=i // len(tasks),
                               env_seed=10_000 + 1000 * s + i, success=ok, keyframes=3, planner_failures=0, truncated=False)
                for s, outcomes in seed_successes.items() for i, ok in enumerate(outcomes)]
    return EvalResult(split, tuple(tasks), tuple(seed_successes), episodes)


def test_ablation_table_sets_ours_beside_the_papers_with_intervals_seeds_and_ratios():
    from dnact_rl.compare import ablation_table
    from dnact_rl.evaluation import EvalResult, wilson_interval

    dnact = EvalResult.merge([_result({s: [True] * 16 + [False] * 4}) for s in (0, 1, 2)])  # 80 % on every seed
    lfs = EvalResult.merge([_result({0: [True] * 14 + [False] * 6}), _result({1: [True] * 18 + [False] * 2}),
                            _result({2: [True] * 16 + [False] * 4})])  # 70, 90, 80: mean 80, std 10
    no_diffusion = _result({0: [True] * 2 + [False] * 18})  # 10 %, one seed
    gen = {"dnact": _result({0: [True] * 5 + [False] * 15})}
    md = ablation_table({"dnact": dnact, "lfs": lfs, "no-diffusion": no_diffusion}, gen)
    rows = {line.split(" | ")[0].lstrip("| "): line.strip("| ").split(" | ") for line in md.splitlines() if line.startswith("| ")}
    assert rows["Method"] == ["Method", "Paper %", "Ours % [95 % Wilson]", "Mean ± std over seeds", "Ratio to DNAct (paper)",
                              "Generalization % [95 % Wilson]", "Note"]
    (lo, hi), (g_lo, g_hi) = wilson_interval(48, 60), wilson_interval(5, 20)  # all 60 test episodes; 20 generalization
    assert rows["DNAct"][1:] == ["59.6", f"80.0 [{100 * lo:.1f}, {100 * hi:.1f}]", "80.0 ± 0.0 (3 seeds)", "1.00 (1.00)",
                                 f"25.0 [{100 * g_lo:.1f}, {100 * g_hi:.1f}]", "reference"]
    assert rows["LfS"][1] == "33.2" and rows["LfS"][3] == "80.0 ± 10.0 (3 seeds)"
    assert rows["LfS"][4] == f"1.00 ({33.2 / 59.6:.2f})"
    assert rows["LfS"][5] == "–" and rows["LfS"][6] == "inside the intervals"
    assert rows["w/o diffusion objective"][3] == "10.0 (1 seed)" and rows["w/o diffusion objective"][4].startswith("0.12 ")
    assert rows["w/o diffusion objective"][6] == "below DNAct's interval"
    # without our DNAct there is nothing to take a ratio to
    alone = ablation_table({"lfs": lfs})
    assert "| LfS | 33.2 |" in alone and alone.splitlines()[2].endswith(f"| – ({33.2 / 59.6:.2f}) | – | – |")


def test_one_methods_seeds_merge_into_mean_and_std_over_seeds_and_one_interval_over_all_episodes():
    from dnact_rl.compare import merge_evaluations
    from dnact_rl.evaluation import Evaluation

    def evaluation(seed, successes):
        r = _result({seed: successes})
        return Evaluation(final=r, best=r, generalization=None, seeds={f"train{seed}": [seed]},
                          final_checkpoints={f"train{seed}": f"ck{seed}"}, best_checkpoints={f"train{seed}": f"ck{seed}"})

    merged = merge_evaluations([evaluation(0, [True] * 3 + [False]), evaluation(1, [True, False, False, False])])
    o = merged.final.overall()
    assert o.n_seeds == 2 and o.mean == pytest.approx(0.5) and o.std == pytest.approx(0.3535534, rel=1e-6)
    assert (o.successes, o.episodes) == (4, 8) and merged.seeds == {"train0": [0], "train1": [1]}
    assert merged.best_checkpoints == {"train0": "ck0", "train1": "ck1"} and merged.generalization is None


@pytest.mark.slow
@pytest.mark.sim
def test_comparison_at_the_smoke_preset_gives_one_run_per_method_with_matching_metrics(tmp_path):
    """collect → features → pretrain → train → evaluate for three methods (~2-3 min on 2 cores)."""
    from dnact_rl.evaluation.report import HEADLINE
    from dnact_rl.tracking import MLflowTracker

    cfg = make_config("smoke", **{"eval.generalization": True})
    tasks = ["DNAct-SlideBlock-v0"]
    res = compare_methods(cfg, "dnact,lfs,actions-from-diffusion", tmp_path, tasks=tasks)
    assert set(res.methods) == {"dnact", "lfs", "actions-from-diffusion"}
    ran = [s for s, _ in res.stages_ran]
    assert ran.count("collect") == 1 and ran.count("pretrain") == 1 and ran.count("train") == 2  # shared stages ran once
    for sub in ("final", "best", "generalization"):
        for ext in ("md", "csv", "json"):
            assert (tmp_path / "eval" / "compare" / sub / f"results.{ext}").is_file()
    assert "| DNAct-SlideBlock-v0 |" in res.markdown and (tmp_path / "eval" / "compare" / "success_final.png").is_file()
    assert res.markdown.startswith("### Ablations") and "| actions from diffusion | 14.2 |" in res.markdown
    for m in res.methods.values():
        assert len(m.final.episodes) == cfg.eval.episodes_per_task * len(cfg.eval.seeds)

    # one experiment, one run per (method, seed), and every method's run has the same metric keys: the headline's
    # and the per-task ones, so the UI's compare view lines them up
    tracker = MLflowTracker.from_config(cfg, tmp_path)
    runs = tracker.client.search_runs([tracker.experiment_id], filter_string="tags.`dnact.kind` = 'method'")
    assert sorted(r.info.run_name for r in runs) == ["actions-from-diffusion/seed0", "dnact/seed0", "lfs/seed0"]
    assert {r.data.tags["dnact.train_seed"] for r in runs} == {"0"}
    keys = [set(r.data.metrics) for r in runs]
    assert keys[0] == keys[1] == keys[2]
    assert set(HEADLINE) | {"success/mean", "success/DNAct-SlideBlock-v0", "best/success/DNAct-SlideBlock-v0"} <= keys[0]
    assert any(k.startswith("generalization/success/") for k in keys[0])
    assert all(r.data.tags["mlflow.parentRunId"] == res.mlflow_run_id for r in runs)
    # the headline: short metrics on each method's run, per method on the comparison's, charts at the top
    assert all(r.data.metrics["success_final"] == r.data.metrics["success/mean"] for r in runs)
    parent = tracker.client.get_run(res.mlflow_run_id)
    assert {f"success_final/{m}" for m in res.methods} | {"wall_minutes"} <= set(parent.data.metrics)
    assert parent.data.tags["mlflow.note.content"].startswith("**DNAct**: success ")
    assert {"success_final.png", "success_best.png"} <= {a.path for a in tracker.client.list_artifacts(res.mlflow_run_id)}
    assert {r.data.params["variant.actions_from_diffusion"] for r in runs} == {"true", "false"}
    # registered policies load back and act on an observation of the suite env
    assert tracker.latest_model_version(f"{cfg.tracking.model_name}-lfs") == "1"
    assert tracker.model_version_by_alias(f"{cfg.tracking.model_name}-lfs", "champion") == "1"  # as the flows register
    model = tracker.load_model(f"models:/{cfg.tracking.model_name}/{tracker.latest_model_version(cfg.tracking.model_name)}")
    import envs
    from dnact_rl import keys

    from dnact_rl.features.language import make_language_encoder

    env = envs.make_env(tasks[0], config=cfg.env, language_encoder=make_language_encoder(cfg.features))
    obs = env.reset()
    arrays = {k: obs.get(k).unsqueeze(0).numpy() for k in (keys.POINT_MAP, keys.POINT_MASK, keys.RGB, keys.PROPRIO, keys.LANG_EMB)}
    env.close()
    action = model.predict(arrays)
    assert action.shape == (1, 9) and abs(float((action[0, 3:7] ** 2).sum()) - 1.0) < 1e-3  # a unit quaternion


def test_cli_has_evaluate_and_compare_with_checked_arguments(capsys):
    from dnact_rl.cli import build_parser

    parser = build_parser()
    args = parser.parse_args(["compare", "--preset", "smoke", "--methods", "dnact,lfs", "--workdir", "w", "--seeds", "0,2"])
    assert args.methods == "dnact,lfs" and args.seeds == (0, 2) and args.func.__name__ == "_compare"
    args = parser.parse_args(["evaluate", "--oracle", "--episodes", "3"])
    assert args.oracle and args.episodes == 3
    with pytest.raises(SystemExit):
        parser.parse_args(["evaluate", "--oracle", "--seeds", "a,b"])
    assert "--seeds must be comma-separated integers" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        parser.parse_args(["evaluate", "--oracle", "--random"])  # one policy source


def test_cli_evaluate_names_an_unknown_model(tmp_path, capsys):
    from dnact_rl.cli import main

    rc = main(["evaluate", "--model", "models:/no-such-policy@champion", "--preset", "smoke", "--workdir", str(tmp_path)])
    assert rc == 2 and "cannot load the model 'models:/no-such-policy@champion'" in capsys.readouterr().err


def test_cli_compare_reports_unknown_methods(tmp_path, capsys):
    from dnact_rl.cli import main

    assert main(["compare", "--preset", "smoke", "--methods", "dnact,perfect", "--workdir", str(tmp_path), "--no-track"]) == 2
    assert "unknown method" in capsys.readouterr().err


def test_cli_compare_takes_distinct_training_seeds_and_not_also_evaluation_seeds(tmp_path, capsys):
    from dnact_rl.cli import build_parser, main

    parser = build_parser()
    assert parser.parse_args(["compare", "--train-seeds", "0,1,2"]).train_seeds == (0, 1, 2)
    assert parser.parse_args(["compare"]).train_seeds is None
    for bad in ("0,0", "a", "-1"):
        with pytest.raises(SystemExit):
            parser.parse_args(["compare", "--train-seeds", bad])
        assert "--train-seeds must be" in capsys.readouterr().err
    rc = main(["compare", "--preset", "smoke", "--train-seeds", "0,1", "--seeds", "0", "--workdir", str(tmp_path), "--no-track"])
    assert rc == 2 and "give --train-seeds or --seeds, not both" in capsys.readouterr().err


@pytest.mark.slow
@pytest.mark.sim
def test_cli_evaluate_oracle_writes_the_tables(tmp_path, capsys):
    import json

    from dnact_rl.cli import main

    rc = main(["evaluate", "--oracle", "--preset", "smoke", "--tasks", "DNAct-SlideBlock-v0", "--episodes", "2",
               "--max-keyframes", "12", "--workdir", str(tmp_path), "--track", "--no-progress"])
    out = capsys.readouterr().out
    assert rc == 0 and "| DNAct-SlideBlock-v0 | 100.0 [" in out
    doc = json.loads((tmp_path / "eval" / "oracle" / "final" / "results.json").read_text())
    assert doc["results"]["oracle"]["summary"]["overall"]["mean"] == 1.0
    assert (tmp_path / "eval" / "oracle" / "success_final.png").is_file() and (tmp_path / "mlflow.db").is_file()


# ============================================================================ compare and the pipeline: one protocol
GEN_TASK = "DNAct-SlideBlock-v0"  # a suite task with a generalization variant


@pytest.fixture(scope="module")
def compared(tmp_path_factory):
    """``compare_methods`` for LfS at the smoke preset, with generalization on (~2-4 min on 2 cores)."""
    cfg = make_config("smoke", **{"eval.generalization": True})
    workdir = tmp_path_factory.mktemp("compare")
    return cfg, workdir, compare_methods(cfg, "lfs", workdir, tasks=[GEN_TASK], logger_factory=lambda c, w: None)


def _outcomes(result):
    return [(e.task, e.variation, e.seed, e.episode, e.env_seed, e.success, e.keyframes, e.planner_failures, e.truncated)
            for e in result.episodes]


@pytest.mark.slow
@pytest.mark.sim
def test_compare_and_the_pipeline_evaluate_the_same_checkpoint_identically(compared, tmp_path):
    """The flows' config for LfS trains the very checkpoint compare trained; the pipeline's evaluate stage
    (in another run folder) plays the same generalization tasks and gives the same episodes."""
    import envs
    from dnact_rl import pipeline
    from dnact_rl.evaluation import Evaluation, seed_config, train_seeds
    from flows.dnact_pipeline import pipeline_config

    cfg, workdir, res = compared
    lfs = res.methods["lfs"]
    flow_cfg = pipeline_config("smoke", [GEN_TASK], lfs=True, overrides={"eval.generalization": True})
    seeds = train_seeds(flow_cfg)
    assert [pipeline.stage_dir(workdir, seed_config(flow_cfg, s), "train") for s in seeds] == lfs.train_dirs
    out = pipeline.run_stages(flow_cfg, tmp_path, given={"train": dict(zip(seeds, lfs.train_dirs))}).folders["evaluate"]
    flow_ev = Evaluation.load(out)
    variants = [v for v in envs.list_generalization_tasks() if envs.task_spec(v).generalization_of == GEN_TASK]
    assert lfs.generalization is not None and list(lfs.generalization.tasks) == list(flow_ev.generalization.tasks) == variants
    for kind in ("final", "best", "generalization"):
        assert _outcomes(getattr(flow_ev, kind)) == _outcomes(getattr(lfs, kind)), kind
    assert flow_ev.best_checkpoints == lfs.evaluation.best_checkpoints


@pytest.mark.slow
@pytest.mark.sim
def test_a_rerun_of_compare_skips_finished_methods(compared):
    cfg, workdir, res = compared
    table = res.tables["final"]["md"].read_text()
    again = compare_methods(cfg, "lfs", workdir, tasks=[GEN_TASK], logger_factory=lambda c, w: None)
    assert res.stages_ran and again.stages_ran == [] and again.methods["lfs"].reused and not res.methods["lfs"].reused
    assert _outcomes(again.methods["lfs"].final) == _outcomes(res.methods["lfs"].final)
    assert again.tables["final"]["md"].read_text() == table


def _copy_workdir(workdir, to):
    """A run folder copied elsewhere (manifests record relative paths: its finished stages stay finished)."""
    import shutil

    shutil.copytree(workdir, to, ignore=shutil.ignore_patterns("mlflow.db*", "mlartifacts", ".dnact.lock"))
    return to


@pytest.mark.slow
@pytest.mark.sim
def test_a_later_call_adds_its_methods_and_seeds_to_the_same_table_without_redoing_finished_units(compared, tmp_path):
    """`compare --methods no-diffusion` after `compare --methods lfs` shows both rows and runs no LfS stage; then
    `compare --methods lfs --train-seeds 0,1` runs only seed 1's train and evaluate stages, and LfS's row is both
    seeds (mean ± std over seeds, the interval over every episode) beside no-diffusion's."""
    from dnact_rl.evaluation import EvalResult

    cfg, workdir, first = compared
    workdir = _copy_workdir(workdir, tmp_path / "w")
    lfs_keys = set(method_stage_keys(cfg, "lfs", tasks=[GEN_TASK]).values())
    second = compare_methods(cfg, "no-diffusion", workdir, tasks=[GEN_TASK], logger_factory=lambda c, w: None)
    assert list(second.methods) == ["lfs", "no-diffusion"] and second.methods["lfs"].reused
    assert not lfs_keys & {k for _, k in second.stages_ran} and "collect" not in {s for s, _ in second.stages_ran}
    ablation = second.tables["ablation"]["md"].read_text()
    assert "| LfS | 33.2 |" in ablation and "| w/o diffusion objective | 51.8 |" in ablation
    assert _outcomes(second.methods["lfs"].final) == _outcomes(first.methods["lfs"].final)

    third = compare_methods(cfg, "lfs", workdir, tasks=[GEN_TASK], train_seeds=[0, 1], logger_factory=lambda c, w: None)
    seed1 = method_stage_keys(cfg, "lfs", tasks=[GEN_TASK], seed=1)
    assert third.stages_ran == [("train", seed1["train"]), ("evaluate", seed1["evaluate"])]
    lfs = third.methods["lfs"]
    assert lfs.seeds == [0, 1] and lfs.units[0].reused and not lfs.units[1].reused
    assert lfs.final.overall().n_seeds == 2 and lfs.final.seeds == (0, 1)
    merged = EvalResult.merge([u.evaluation.final for u in lfs.units.values()])
    assert _outcomes(lfs.final) == _outcomes(merged) and len(lfs.final.episodes) == 2 * len(first.methods["lfs"].final.episodes)
    assert set(third.methods) == {"lfs", "no-diffusion"}  # the union: no-diffusion's row stays
    row = next(line for line in third.markdown.splitlines() if line.startswith("| LfS |"))
    assert "(2 seeds)" in row and " ± " in row


@pytest.mark.slow
@pytest.mark.sim
def test_an_interrupted_unit_resumes_its_training_from_the_last_checkpoint(compared, tmp_path, monkeypatch, caplog):
    """A compare call killed after training's step-2 checkpoint: the next call trains steps 3 and 4 only, from that
    checkpoint (left as it was), and ends with the weights of the uninterrupted run."""
    import shutil

    import torch

    import dnact_rl.train.loop as loop
    from storage.checkpoints import load_checkpoint

    cfg, workdir, first = compared
    (reference,) = first.methods["lfs"].train_dirs
    workdir = _copy_workdir(workdir, tmp_path / "w")
    keys = method_stage_keys(cfg, "lfs", tasks=[GEN_TASK])
    train_dir = next((workdir / "train").glob(f"*-{keys['train']}"))
    shutil.rmtree(train_dir)
    shutil.rmtree(next((workdir / "evaluate").glob(f"*-{keys['evaluate']}")))

    class Killed(Exception):
        pass

    real_step, steps = loop.train_step, []

    def train_step(*args, **kwargs):
        steps.append(len(steps) + 1)
        if len(steps) == cfg.train.checkpoint_every + 1:
            raise Killed("killed after the first checkpoint")
        return real_step(*args, **kwargs)

    monkeypatch.setattr(loop, "train_step", train_step)
    with pytest.raises(Killed):
        compare_methods(cfg, "lfs", workdir, tasks=[GEN_TASK], logger_factory=lambda c, w: None)
    checkpoints = train_dir / "run" / "checkpoints"
    assert [p.name for p in checkpoints.iterdir()] == ["step_000002"]
    kept = {f.name: f.stat().st_mtime_ns for f in (checkpoints / "step_000002").iterdir()}

    steps.clear()
    with caplog.at_level("INFO", logger="dnact_rl.train.loop"):
        again = compare_methods(cfg, "lfs", workdir, tasks=[GEN_TASK], logger_factory=lambda c, w: None)
    assert f"resumed from {checkpoints / 'step_000002'} (step 2)" in caplog.text
    assert len(steps) == cfg.train.iterations - 2  # steps 3 and 4 only
    assert {f.name: f.stat().st_mtime_ns for f in (checkpoints / "step_000002").iterdir()} == kept
    assert [s for s, _ in again.stages_ran] == ["train", "evaluate"]
    a, _ = load_checkpoint(checkpoints / "step_000004")
    b, _ = load_checkpoint(reference / "run" / "checkpoints" / "step_000004")
    for k in b["model"]:
        assert torch.allclose(a["model"][k], b["model"][k], atol=1e-6, rtol=0), k
    assert _outcomes(again.methods["lfs"].final) == _outcomes(first.methods["lfs"].final)
