"""One protocol for every method: the registry, shared stages, and the comparison end to end."""
from __future__ import annotations

import pytest

from dnact_rl.compare import METHODS, CompareError, compare_methods, method_config, method_stage_keys, resolve_methods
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
    assert k["diffusion-actions"]["train"] == k["dnact"]["train"]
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
    via_flag = pipeline.method_stage_keys(pipeline_config("smoke", list(SUITE[:1]), pretrain_tasks=list(SUITE[1:])))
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
    assert dict(METHODS["diffusion-actions"].inference_overrides) == ablation_overrides({"actions_from_diffusion": True})


@pytest.mark.slow
@pytest.mark.sim
def test_comparison_at_the_smoke_preset_gives_one_run_per_method_with_matching_metrics(tmp_path):
    """collect → features → pretrain → train → evaluate for three methods (~2-3 min on 2 cores)."""
    from dnact_rl.tracking import MLflowTracker

    cfg = make_config("smoke", **{"eval.generalization": False})
    tasks = ["DNAct-SlideBlock-v0"]
    res = compare_methods(cfg, "dnact,lfs,diffusion-actions", tmp_path, tasks=tasks)
    assert set(res.methods) == {"dnact", "lfs", "diffusion-actions"}
    ran = [s for s, _ in res.stages_ran]
    assert ran.count("collect") == 1 and ran.count("pretrain") == 1 and ran.count("train") == 2  # shared stages ran once
    for sub in ("final", "best"):
        for ext in ("md", "csv", "json"):
            assert (tmp_path / "eval" / "compare" / sub / f"results.{ext}").is_file()
    assert "| DNAct-SlideBlock-v0 |" in res.markdown and (tmp_path / "eval" / "compare" / "success_final.png").is_file()
    for m in res.methods.values():
        assert len(m.final.episodes) == cfg.eval.episodes_per_task * len(cfg.eval.seeds)

    tracker = MLflowTracker.from_config(cfg, tmp_path)
    runs = tracker.client.search_runs([tracker.experiment_id], filter_string="tags.`dnact.kind` = 'method'")
    assert sorted(r.info.run_name for r in runs) == ["diffusion-actions", "dnact", "lfs"]
    names = [{k for k in r.data.metrics if k.startswith(("success/", "best/success/"))} for r in runs]
    assert names[0] == names[1] == names[2] and "success/mean" in names[0] and "success/DNAct-SlideBlock-v0" in names[0]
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
