"""`activegeo demo --preset tiny` end to end, its rerun, and one reproduced table."""

import json

import pytest
import torch

from activegeo.cli.main import main
from activegeo.geometry.pose_prior import VIEW_TRACKS_WEIGHT
from activegeo.pipeline import format_table

EVALS = ["test-PBL-passive", "test-PBL-fixed2", "test-PBL-random", "test-PBL-sft", "test-PBL-grpo-lam0.01",
         "test-PBL-oracle", "zeroshot-PB-passive", "zeroshot-PB-grpo-lam0.01"]


@pytest.fixture(scope="module")
def demo_dir(tmp_path_factory):
    out = tmp_path_factory.mktemp("demo") / "tiny"
    assert main(["demo", "--preset", "tiny", "--out", str(out), "--workers", "1", "--no-progress"]) == 0
    return out


def test_demo_writes_every_stage_metrics_and_report(demo_dir):
    for run in ("encoder", "base", "multiview", "track-head", "sft", "grpo-lam0.01"):
        assert json.loads((demo_dir / "runs" / run / "latest.json").read_text())["done"]
    for name in EVALS:
        m = json.loads((demo_dir / "eval" / name / "metrics.json").read_text())
        for key in ("split", "prompt", "policy", "episodes", "miou", "acc25", "acc50", "avg_views"):
            assert key in m, (name, key)
        assert 0.0 <= m["miou"] <= 1.0 and 1.0 <= m["avg_views"] <= 7.0
        lines = (demo_dir / "eval" / name / "episodes.jsonl").read_text().splitlines()
        assert len(lines) == m["episodes"]
        assert m["miou"] == pytest.approx(sum(json.loads(x)["final_iou"] for x in lines) / len(lines))
    passive = json.loads((demo_dir / "eval" / "test-PBL-passive" / "metrics.json").read_text())
    assert passive["avg_views"] == 1.0 and passive["split"] == "test" and passive["prompt"] == "P+B+L"
    summary = json.loads((demo_dir / "summary.json").read_text())
    # the data build stored every image's pixels: the processes (each training run has its
    # own) read them from that store, none decoded one, and each read some again from memory
    images = summary["images"]
    assert images["decoded"] == 0 and images["from_disk"] > 0 and images["from_memory"] > 0
    assert summary["machine"]["cpu_capability"] == torch.backends.cpu.get_cpu_capability()  # what it ran on
    assert len(summary["rows"]) == 14  # 7 rows (passive, multi-view at 1 view, fixed 2, random, SFT, GRPO, oracle) x 2 splits
    assert (demo_dir / "report" / "index.html").is_file()
    assert (demo_dir / "table.md").read_text().strip() == format_table(summary["rows"])


def test_the_demo_trains_stage_1_and_the_policies_and_evaluates_with_the_pose_prior_band_and_tracks(demo_dir):
    def cfg(path):
        return json.loads((demo_dir / path).read_text())

    base = cfg("runs/base/train_config.json")
    assert not base["pose_prior"] and not base["epipolar"]  # stage 0 is the paper's single view
    for run in ("multiview", "oracle", "sft", "grpo-lam0.01"):
        c = cfg(f"runs/{run}/train_config.json")
        assert c["pose_prior"] and c["epipolar"], run
        # the view tracks join the policy stages and evaluations; stage 1 trains without them
        assert c.get("view_tracks", 0.0) == (0.0 if run == "multiview" else VIEW_TRACKS_WEIGHT), run
    c = cfg("eval/test-PBL-fixed2/eval_config.json")
    assert c["pose_prior"] and c["epipolar"] and c["view_tracks"] == VIEW_TRACKS_WEIGHT
    # the policy stages and the active rows use the multi-view localizer with its track head
    head = cfg("runs/track-head/train_config.json")
    assert head["localizer"] == str(demo_dir / "runs" / "multiview")
    for run in ("oracle", "sft", "grpo-lam0.01"):
        assert cfg(f"runs/{run}/train_config.json")["localizer"] == str(demo_dir / "runs" / "track-head"), run
    assert c["localizer"] == str(demo_dir / "runs" / "track-head")
    assert cfg("eval/test-PBL-multiview-fixed1/eval_config.json")["localizer"] == str(demo_dir / "runs" / "multiview")
    # the track-head run answers with the same-object mean: the active rows keep each step's own decode beside it
    assert head["answer_overlap"] == 0.3 and cfg("runs/track-head/ckpt-0000060/config.json")["config"]["answer_overlap"] == 0.3
    rows = [json.loads(x) for x in (demo_dir / "eval" / "test-PBL-fixed2" / "episodes.jsonl").read_text().splitlines()]
    assert all(len(r["decodes"]) == len(r["boxes"]) == 2 and r["boxes"][0] == r["decodes"][0] for r in rows)
    assert not any("decodes" in json.loads(x) for x in
                   (demo_dir / "eval" / "test-PBL-passive" / "episodes.jsonl").read_text().splitlines())


def test_the_demo_sft_learns_on_the_oracles_states_and_on_those_its_first_round_visits(demo_dir):
    def cfg(run):
        return json.loads((demo_dir / "runs" / run / "train_config.json").read_text())

    runs = demo_dir / "runs"
    assert cfg("sft-oracle")["oracle"] == cfg("sft")["oracle"] == str(runs / "oracle")
    assert cfg("sft-oracle")["visited"] is None and cfg("oracle")["policy"] is None
    visited = cfg("sft-visited")
    assert visited["policy"] == str(runs / "sft-oracle") and cfg("sft")["visited"] == str(runs / "sft-visited")
    # the labelled run takes the oracle's episodes, with the first round's policy at the controls
    assert {k: v for k, v in visited.items() if k not in ("out", "policy")} == \
        {k: v for k, v in cfg("oracle").items() if k not in ("out", "policy")}
    assert json.loads((runs / "sft-visited" / "metrics.json").read_text())["policy"] == str(runs / "sft-oracle")
    assert cfg("grpo-lam0.01")["sft"] == str(runs / "sft")


def test_demo_rerun_skips_every_stage(demo_dir, capsys):
    assert main(["demo", "--preset", "tiny", "--out", str(demo_dir), "--no-progress"]) == 0
    out = capsys.readouterr().out
    stage_lines = [line for line in out.splitlines() if line.startswith("[")]
    assert all("already done" in line for line in stage_lines if "report" not in line)


def test_reproduce_a_table_reuses_the_demo_runs(demo_dir, capsys):
    assert main(["reproduce", "--table", "2b", "--preset", "tiny", "--out", str(demo_dir), "--no-progress"]) == 0
    text = (demo_dir / "tables" / "2b.md").read_text()
    assert "| passive |" in text and "0.390 / 0.639 / 0.436 (1.000)" in text  # the paper's row
    rows = json.loads((demo_dir / "tables" / "2b.json").read_text())["rows"]
    assert [r["label"] for r in rows] == ["passive", "SFT", "SFT+GRPO"]
    assert ": running" not in capsys.readouterr().out  # every run and evaluation was reused


def test_the_seeds_table_gives_each_row_per_seed_and_paired_differences_by_hand(demo_dir):
    from activegeo.seeds import PAIRS, write_seeds_table

    path = write_seeds_table(demo_dir, "tiny", seeds=(0, 1), workers=1, progress=False)
    table = json.loads(path.with_suffix(".json").read_text())
    demo = {(r["split"], r["label"]): r["miou"] for r in json.loads((demo_dir / "summary.json").read_text())["rows"]}
    assert table["seeds"] == [0, 1] and len(table["rows"]) == len(demo)
    for row in table["rows"]:
        a, b = row["seeds"]
        assert a == demo[(row["split"], row["label"])]  # seed 0 is the demo's own run
        assert row["miou_mean"] == pytest.approx((a + b) / 2)
        assert row["miou_sd"] == pytest.approx(abs(a - b) / 2**0.5)  # the sample sd of two

    def final_ious(root, name):
        return {r["episode"]: r["final_iou"] for r in map(json.loads, (root / "eval" / name / "episodes.jsonl").open())}

    seed1 = demo_dir / "seeds" / "seed1"
    sft, random = final_ious(seed1, "test-PBL-sft"), final_ious(seed1, "test-PBL-random")
    by_hand = sum(sft[e] - random[e] for e in sft) / len(sft)
    found = {(p["seed"], p["split"], p["a"], p["b"]): p for p in table["paired"]}
    assert found[(1, "test", "SFT", "random 1-4 views")]["diff"] == pytest.approx(by_hand)
    assert {(a, b) for _, split, a, b in found if split == "test"} == set(PAIRS)
    for m in table["paired_mean"]:
        diffs = [found[(s, m["split"], m["a"], m["b"])]["diff"] for s in (0, 1)]
        assert m["diffs"] == diffs and m["mean"] == pytest.approx(sum(diffs) / 2)
    assert "| test | SFT+GRPO (λ=0.01) | fixed 2 views |" in path.read_text()


def test_reproduce_table_1a_trains_and_evaluates_the_four_baselines(demo_dir):
    assert main(["reproduce", "--table", "1a", "--preset", "tiny", "--out", str(demo_dir), "--no-progress"]) == 0
    text = (demo_dir / "tables" / "1a.md").read_text()
    for label in ("DetGeo-style", "OCGNet-style", "ReCOT-style (6 steps)", "TROGeo-style",
                  "MoPT without the pose prior", "MoPT", "ActiveMoPT"):
        assert f"| {label} |" in text
    assert "0.327 / 0.483 / 0.321 (1.000)" in text  # the paper's DetGeo row
    rows = json.loads((demo_dir / "tables" / "1a.json").read_text())["rows"]
    assert len(rows) == 14 and {r["prompt"] for r in rows} == {"P"}
    assert [r["split"] for r in rows] == ["test", "zeroshot"] * 7
    assert all(r["avg_views"] == 1.0 for r in rows[:12])  # baselines and MoPT are passive
    # the baselines and the like-for-like MoPT row run without the pose prior, MoPT with it
    configs = [json.loads((demo_dir / "eval" / name / "eval_config.json").read_text())
               for name in ("test-P-baseline-detgeo", "test-P-passive-noprior", "test-P-passive")]
    assert [c.get("pose_prior", False) for c in configs] == [False, False, True]
    for arch in ("detgeo", "ocgnet", "recot", "trogeo"):
        cfg = json.loads((demo_dir / "runs" / f"baseline-{arch}" / "train_config.json").read_text())
        facts = json.loads((demo_dir / "runs" / f"baseline-{arch}" / "run.json").read_text())
        assert facts["model_resolved"]["architecture"] == arch and cfg["steps"] == 20


def test_reproduce_aux_table_trains_a_base_without_the_auxiliary(demo_dir):
    assert main(["reproduce", "--table", "aux", "--preset", "tiny", "--out", str(demo_dir), "--no-progress"]) == 0
    rows = json.loads((demo_dir / "tables" / "aux.json").read_text())["rows"]
    assert [r["label"] for r in rows] == ["with the auxiliary"] * 2 + ["without the auxiliary"] * 2
    cfg = json.loads((demo_dir / "runs" / "base-noaux" / "train_config.json").read_text())
    assert cfg["aux_centre"] is False
    with_aux = json.loads((demo_dir / "runs" / "base" / "train_config.json").read_text())
    assert with_aux["aux_centre"] is True and with_aux["steps"] == cfg["steps"]


def test_reproduce_agent_table_has_every_policy_on_both_splits(demo_dir):
    assert main(["reproduce", "--table", "agent", "--preset", "tiny", "--out", str(demo_dir), "--no-progress"]) == 0
    rows = json.loads((demo_dir / "tables" / "agent.json").read_text())["rows"]
    assert [r["split"] for r in rows] == ["test"] * 12 + ["zeroshot"] * 12
    assert {r["prompt"] for r in rows[:12]} == {"P+B+L"} and {r["prompt"] for r in rows[12:]} == {"P+B"}
    by_label = {r["label"]: r for r in rows[:12]}
    assert by_label["passive (MoPT base, 1 view)"]["avg_views"] == 1.0
    assert by_label["multi-view localizer, 1 view"]["avg_views"] == 1.0
    assert by_label["fixed 3 views"]["avg_views"] == 3.0 and by_label["fixed 4 views"]["avg_views"] == 4.0
    assert {"best fixed order (chosen on train)", "SFT", "SFT+GRPO (λ=0.0)", "SFT+GRPO (λ=0.1)",
            "greedy oracle (uses GT)"} <= set(by_label)
    for lam in (0.0, 0.01, 0.1):
        cfg = json.loads((demo_dir / "runs" / f"grpo-lam{lam}" / "train_config.json").read_text())
        assert cfg["lam"] == lam


def test_a_changed_setting_reruns_what_depends_on_it_instead_of_reusing_stale_results(
        demo_dir, tmp_path, monkeypatch, capsys):
    import dataclasses
    import shutil

    from activegeo.pipeline import run_demo
    from activegeo.train import localizer

    ws = tmp_path / "tiny"
    shutil.copytree(demo_dir, ws)
    before = json.loads((ws / "eval" / "test-PBL-fixed2" / "metrics.json").read_text())
    tiny = localizer.PRESETS["tiny"]
    monkeypatch.setitem(tiny, "multiview", dataclasses.replace(tiny["multiview"], lr=5e-3))
    capsys.readouterr()
    rows, _ = run_demo(ws, "tiny", progress=False)
    out = capsys.readouterr().out
    assert "localizer multiview (multiview): settings changed (lr 0.0005 -> 0.005)" in out
    assert "localizer base (single): already done" in out  # untouched by the change
    after = json.loads((ws / "eval" / "test-PBL-fixed2" / "metrics.json").read_text())
    assert after["miou"] != before["miou"]  # the new number, not the stale one
    assert next(r for r in rows if r["label"] == "fixed 2 views")["miou"] == after["miou"]
    assert json.loads((ws / "runs" / "multiview" / "train_config.json").read_text())["lr"] == 5e-3
    stale = list((ws / "stale" / "eval").glob("test-PBL-fixed2-*"))
    assert len(stale) == 1 and json.loads((stale[0] / "metrics.json").read_text())["miou"] == before["miou"]
    run_demo(ws, "tiny", progress=False)  # and now the new results are reused
    assert all("already done" in line for line in capsys.readouterr().out.splitlines() if line.startswith("["))


def test_a_trainer_refuses_to_continue_a_run_made_with_other_settings(demo_dir, tmp_path, capsys):
    import shutil

    run = tmp_path / "base"
    shutil.copytree(demo_dir / "runs" / "base", run)
    code = main(["train", "localizer", "--data", str(demo_dir / "data"), "--out", str(run), "--preset", "tiny",
                 "--lr", "0.002", "--resume", "--no-progress"])
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 2 and len(err) == 1
    assert "other settings (lr 0.001 -> 0.002" in err[0]


def test_a_fresh_process_returns_the_result_and_the_one_line_error():
    from activegeo.data.dataset import GeoDataset
    from activegeo.pipeline import run_in_fresh_process
    from activegeo.utils.errors import UserError

    assert run_in_fresh_process(divmod, 17, 5) == (3, 2)
    with pytest.raises(UserError) as here:
        GeoDataset("/no/such/dataset", "train")
    with pytest.raises(UserError) as there:
        run_in_fresh_process(GeoDataset, "/no/such/dataset", "train")
    assert str(there.value) == str(here.value) == "/no/such/dataset: dataset folder does not exist"


def test_the_agent_s_localizer_is_the_track_head_run_only_where_the_view_tracks_read_it(tmp_path):
    from activegeo.pipeline import Workspace

    assert Workspace(tmp_path, "tiny").agent_localizer == "track-head"
    for off in ({"track_head": False}, {"view_tracks": 0.0}, {"pose_prior": False}, {"reid": False}):
        assert Workspace(tmp_path, "tiny", **off).agent_localizer == "multiview", off
