"""Teacher training on a tiny synthetic dataset with a tiny random backbone (``ci`` profile):
checkpoint, metrics.jsonl, report.json keys, resume and the fine-tuning stage; evaluation helpers."""
import json

import numpy as np
import pytest
import torch

from hapticwam.data.synthetic import write_synthetic_dataset
from hapticwam.data.windows import WindowSampler
from hapticwam.data.manifest import episode_paths
from hapticwam.models.dit import DiT, DiTConfig
from hapticwam.models.vae import CausalVideoVAE, VAEConfig
from hapticwam.models.backbone import save_backbone
from hapticwam.models.wam import load_wam
from hapticwam.models.wam_loss import LOSS_TERMS
from hapticwam.checkpoint import read_checkpoint_config
from hapticwam.train.evaluation import evaluation_batches, macro_f1
from hapticwam.configs import get_profile
from hapticwam.train.runner import REPORT
from hapticwam.train.teacher import StepBatches, train_teacher

GRID = (12, 9)



@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    root = tmp_path_factory.mktemp("teacher") / "data"
    write_synthetic_dataset(root, tactile_grid=GRID)
    return root


@pytest.fixture(scope="module")
def backbone_dir(tmp_path_factory):
    torch.manual_seed(0)
    dit = DiT(DiTConfig(width=32, depth=2, heads=2, text_dim=32))
    with torch.no_grad():                        # as after pretraining: adaLN-Zero layers non-zero
        for m in [b.adaLN_modulation[-1] for b in dit.blocks] + [dit.final_layer.adaLN_modulation[-1],
                                                                  dit.final_layer.linear]:
            m.weight.normal_(0, 0.05)
            m.bias.normal_(0, 0.05)
    out = tmp_path_factory.mktemp("teacher") / "backbone"
    save_backbone(out, CausalVideoVAE(VAEConfig(base_channels=8)), dit)
    return out


@pytest.fixture(scope="module")
def trained(dataset, backbone_dir, tmp_path_factory):
    out = tmp_path_factory.mktemp("teacher") / "run"
    report = train_teacher(dataset, backbone_dir, out, profile="ci", progress=False)
    return out, report


def test_train_teacher_writes_checkpoint_metrics_and_report(trained):
    out, report = trained
    assert read_checkpoint_config(out, expected_kind="teacher")["kind"] == "teacher"
    assert (out / "weights.safetensors").is_file() and (out / "normalizers.json").is_file()
    lines = [json.loads(ln) for ln in (out / "metrics.jsonl").read_text().splitlines()]
    assert [r["step"] for r in lines if "loss" in r] == [2, 4, 6, 8, 10, 12]
    assert all(np.isfinite(r["loss"]) for r in lines if "loss" in r)
    assert any("eval/loss" in r for r in lines) and all(k in lines[-1] for k in LOSS_TERMS)
    on_disk = json.loads((out / REPORT).read_text())
    assert on_disk["steps"] == report["steps"] == 12 and on_disk["kind"] == "teacher"
    for k in ("loss",) + LOSS_TERMS:
        assert set(on_disk["val_loss"][k]) == {"initial", "final"}
        assert np.isfinite(on_disk["val_loss"][k]["final"])
    for k in ("event_accuracy", "event_macro_f1", "event_majority_accuracy", "event_majority_macro_f1"):
        assert 0.0 <= on_disk["event"][k] <= 1.0
    for k in ("action_mse_sampled", "action_mse_x0", "action_mse_repeat_last"):
        assert on_disk["action"][k] >= 0.0
    assert set(on_disk["baselines"]) >= {"beats_event_baseline", "beats_action_baseline", "learning_works"}
    assert isinstance(on_disk["learning_works"], bool)
    tr, tot = on_disk["params"]["trainable"], on_disk["params"]["total"]
    assert 0 < tr < tot
    model = load_wam(out, expected_kind="teacher")
    assert not model.student and model.report_params() == (tr, tot)


def test_resume_and_finetune(trained, dataset, backbone_dir, tmp_path):
    out, report = trained
    n_lines = len((out / "metrics.jsonl").read_text().splitlines())
    again = train_teacher(dataset, backbone_dir, out, profile="ci", resume=True, progress=False)
    assert again["steps"] == 12
    assert again["val_loss"]["loss"]["initial"] == report["val_loss"]["loss"]["initial"]
    assert again["final"] == report["final"]                    # same deployed weights
    assert len((out / "metrics.jsonl").read_text().splitlines()) == n_lines
    exp = get_profile("ci").replace("model", grip_loss_weight=4.0, locator_frame="start", history_noise=0.002)
    ft = train_teacher(dataset, None, tmp_path / "ft", config=exp, finetune_from=out, progress=False)
    assert ft["stage"] == "finetune" and ft["steps"] == 4
    cfg = read_checkpoint_config(tmp_path / "ft", expected_kind="teacher")["config"]
    assert cfg["finetune_from"] == str(out) and cfg["stage"] == "finetune"
    # the fine-tune trained with the config's gripper loss weight, on the checkpoint's model
    assert cfg["model"]["grip_loss_weight"] == 4.0 and cfg["model"]["locator_frame"] == "start"
    assert cfg["model"]["history_noise"] == 0.002
    assert read_checkpoint_config(out, expected_kind="teacher")["config"]["model"]["grip_loss_weight"] == 1.0
    lines = [json.loads(ln) for ln in (tmp_path / "ft" / "metrics.jsonl").read_text().splitlines()]
    lr_lora = [r["lr/lora"] for r in lines if "lr/lora" in r]
    lr_new = [r["lr/new"] for r in lines if "lr/new" in r]
    assert lr_lora and 0 < max(lr_lora) <= 1e-4 * 0.2 + 1e-12 and 0 < max(lr_new) <= 3e-4 * 0.2 + 1e-12


def test_step_batches_are_deterministic_and_rank_disjoint(dataset):
    s = WindowSampler(episode_paths(dataset, split="train"))
    nb = StepBatches(s, 4)
    assert nb.indices(3) == StepBatches(s, 4).indices(3)
    r0, r1 = nb.indices(2, rank=0, world=2), nb.indices(2, rank=1, world=2)
    assert not set(r0) & set(r1)
    epoch = [i for step in range(len(s) // 4) for i in nb.indices(step)]   # one epoch: no repeats
    assert len(set(epoch)) == len(epoch) == len(s) // 4 * 4
    b = nb(0)
    assert isinstance(b["rgb"], torch.Tensor) and b["rgb"].shape[0] == 4 and isinstance(b["episode"], list)
    assert len(evaluation_batches(s, 2, 3)) == 2


def test_macro_f1_by_hand():
    true = np.array([0, 0, 1, 2])
    pred = np.array([0, 1, 1, 0])
    # class 0: tp 1 fp 1 fn 1 -> 0.5; class 1: tp 1 fp 1 fn 0 -> 2/3; class 2: tp 0 fn 1 -> 0
    assert macro_f1(pred, true) == pytest.approx((0.5 + 2 / 3 + 0.0) / 3)
    assert macro_f1(np.zeros(4, int), np.zeros(4, int)) == 1.0
