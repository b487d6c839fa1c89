"""Backbone pretraining on the "ci" profile over a tiny synthetic 64 x 64 dataset."""
import json
import math

import numpy as np
import pytest
import torch

from hapticwam.data.clips import ClipSource, resize_images
from hapticwam.data.manifest import DatasetWriter, episode_paths
from hapticwam.data.synthetic import synthetic_episode
from hapticwam.models.dit import DiT
from hapticwam.models.vae import CausalVideoVAE
from hapticwam.checkpoint import CheckpointError, load_checkpoint
from hapticwam.models.backbone import load_backbone, load_vae
from hapticwam.train.pretrain import pretrain


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    root = tmp_path_factory.mktemp("pre") / "ds"
    w = DatasetWriter(root, {"name": "ci", "collect": {"val_fraction": 0.11}}, ["test"])
    for task in ("waffles", "egg"):
        for i, kind in enumerate(("nominal", "nominal", "failure")):
            a, m = synthetic_episode(task, i, kind, duration=6.0, rgb_size=(64, 64))
            w.add(f"{task}-{kind}-{i}", a, m)
    w.finalize()
    return root


def test_clip_source_is_deterministic(dataset):
    src = ClipSource(episode_paths(dataset, split="train"))
    a, ta = src.sample_clips(np.random.default_rng(3), 2)
    b, tb = src.sample_clips(np.random.default_rng(3), 2)
    assert a.shape == (2, 13, 64, 64, 3) and a.dtype == np.uint8 and np.array_equal(a, b) and ta == tb
    g = src.sample_gel(np.random.default_rng(0), 3)
    assert g.shape == (3, 64, 64, 3) and g.dtype == np.uint8
    f1, f2 = src.fixed_clips(5)[0], src.fixed_clips(5)[0]
    assert np.array_equal(f1, f2)
    assert resize_images(np.zeros((2, 36, 48, 3), np.uint8), (64, 64)).shape == (2, 64, 64, 3)


def test_pretrain_ci_writes_checkpoints_and_report(dataset, tmp_path):
    out = tmp_path / "bb"
    rep = pretrain(dataset, out, profile="ci")
    on_disk = json.loads((out / "report.json").read_text())
    assert on_disk["vae"]["steps"] == 20 and on_disk["backbone"]["steps"] == 20
    assert rep["eval_split"] == "val" and rep["n_val_episodes"] >= 1
    for k in ("psnr_rgb_val", "psnr_gel_val", "initial_loss", "final_loss"):
        assert math.isfinite(on_disk["vae"][k]), k
    assert on_disk["vae"]["final_loss"] < on_disk["vae"]["initial_loss"]
    assert on_disk["vae"]["psnr_rgb_val"] > on_disk["vae"]["initial_psnr_rgb_val"]
    for k in ("initial_val_loss", "final_val_loss"):
        assert math.isfinite(on_disk["backbone"][k])
    assert on_disk["backbone"]["final_val_loss"] < on_disk["backbone"]["initial_val_loss"]
    assert on_disk["params"]["dit"] > 0 and on_disk["params"]["text_encoder"] == 0

    from hapticwam.configs import get_profile
    for stage in ("vae", "backbone"):                               # the resolved config it ran with
        stored = json.loads((out / stage / "config.json").read_text())["config"]
        assert stored["experiment"] == json.loads(json.dumps(get_profile("ci").to_dict()))
    vae, dit, text, meta = load_backbone(out)
    assert isinstance(vae, CausalVideoVAE) and isinstance(dit, DiT) and meta["kind"] == "backbone"
    assert not any(p.requires_grad for m in (vae, dit) for p in m.parameters())
    assert torch.allclose(vae.scale, torch.tensor(on_disk["vae"]["latent_scale"]))
    assert not torch.allclose(vae.scale, torch.ones_like(vae.scale))          # latent stats were fitted
    sd = load_checkpoint(out / "backbone", expected_kind="backbone")[0]
    for k, v in dit.state_dict().items():
        assert torch.equal(sd[f"dit.{k}"], v)
    vae2, _ = load_vae(out / "vae")
    for k, v in vae2.state_dict().items():
        assert torch.equal(vae.state_dict()[k], v)
    with pytest.raises(CheckpointError, match="'vae' checkpoint, but a 'backbone' checkpoint was expected"):
        load_backbone(out / "vae")
    lines = (out / "vae" / "metrics.jsonl").read_text().splitlines()
    assert any("eval/psnr_rgb" in ln for ln in lines)

    again = pretrain(dataset, out, profile="ci", resume=True)     # both stages done: loaded, not retrained
    assert again["vae"] == rep["vae"] and again["backbone"] == rep["backbone"]
