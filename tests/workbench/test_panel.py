"""The notebook panel: widget callbacks triggered programmatically drive the LiveSession, the plot
follows the session's series, and the ablation / sampler widgets reach the policy's PolicyConfig."""
import numpy as np
import pytest
import torch

from hapticwam.configs import ModelConfig
from hapticwam.data import schema
from hapticwam.data.tasks import registered
from hapticwam.models.dit import DiT, DiTConfig
from hapticwam.models.vae import CausalVideoVAE, VAEConfig
from hapticwam.models.wam import HapticWAM, student_from_teacher
from hapticwam.configs import PolicyConfig
from hapticwam.policy.replan import HapticWAMPolicy
from workbench.notebook import show_viewer
from workbench.panel import available_models, panel


def tiny_student_policy() -> HapticWAMPolicy:
    """A tiny random student (as tests/policy/conftest.py builds one), 2 candidates, 2 flow steps."""
    torch.manual_seed(0)
    cfg = ModelConfig(text_dim=32, hht_width=16, acc_hidden=16, lora_rank=4, lora_alpha=4.0)
    teacher = HapticWAM(cfg, student=False, vae=CausalVideoVAE(VAEConfig(base_channels=8)),
                        dit=DiT(DiTConfig(width=32, depth=2, heads=2, text_dim=32)))
    return HapticWAMPolicy(student_from_teacher(teacher.eval()).eval(), PolicyConfig(n_candidates=2, flow_steps=2))


@pytest.fixture
def expert_panel(server, tmp_path):
    p = panel("waffles", 101, "expert", checkpoints=tmp_path, server=server, run_steps=4, plot_every=2)
    yield p
    p.shutdown()


def test_available_models_lists_present_checkpoints(tmp_path):
    assert available_models(tmp_path) == {"expert": "expert"}
    for name in ("student", "dp"):
        (tmp_path / name).mkdir()
        (tmp_path / name / "config.json").write_text("{}")
    assert available_models(tmp_path) == {"expert": "expert", "student": str(tmp_path / "student"),
                                          "dp": str(tmp_path / "dp")}
    with pytest.raises(ValueError, match="not available"):
        panel(model="teacher", checkpoints=tmp_path / "none")


def test_the_buttons_advance_the_trial_and_the_plot(expert_panel):
    p = expert_panel
    s = p.session
    png0 = p.plot.value
    for _ in range(3):
        p.step_button.click()
    assert s.time == pytest.approx(0.3) and p.progress.value == 3 and p.progress.description == "t = 0.3 s"
    series = s.series.arrays()
    np.testing.assert_allclose(p.pinch_lines[0].get_xdata(), series["t"])
    np.testing.assert_allclose(p.pinch_lines[1].get_ydata(), series["pinch"][:, 1])
    assert p.plot.value[:8] == b"\x89PNG\r\n\x1a\n" and p.plot.value != png0
    p.run_button.click()                                        # "run": steps/run = 4
    assert s.n_steps == 7 and len(s.series) == 8 and p.progress.value == 7
    assert p.progress.max == 140                           # 14 s at 10 Hz
    assert "step 7" in p.info.value and p.url in p.info.value
    # the expert has no sampler: its config widgets are disabled and reach nothing
    assert p.zero_contact.disabled and p.candidates.disabled and p.policy_config() == {}
    p.reset_button.click()
    assert s.time == 0.0 and len(s.series) == 1 and p.progress.value == 0
    p.seed.value = 103                                     # dropdown observers fire on assignment
    assert s.seed == 103 and s.time == 0.0
    p.step_button.click()
    p.task.value = "egg"
    assert s.task == "egg" and s.env.task == "egg" and s.time == 0.0 and s.seed == 103
    assert p.url in show_viewer(p).html()


def test_ablation_toggles_and_sliders_reach_the_policy_config(server, tmp_path):
    policy = tiny_student_policy()
    p = panel("waffles", 101, policy, checkpoints=tmp_path, server=server)
    try:
        assert p.model.value == "custom" and not p.zero_contact.disabled
        p.candidates.value, p.flow_steps.value = 3, 2
        assert policy.cfg.n_candidates == 3 and policy.cfg.flow_steps == 2
        assert not policy.cfg.zero_contact and not policy.cfg.zero_acc
        p.step_button.click()
        rec = p.session.last_record
        assert rec.actions.shape == (3, 16, 7) and p.session.predicted.arrows[0].shaft.visible
        probs = p.session.series.arrays()["event_probs"][-1]
        np.testing.assert_allclose(probs, rec.event_probs[rec.chosen, 0], rtol=1e-6)
        np.testing.assert_allclose(p.prob_lines[2].get_ydata()[-1], probs[2], rtol=1e-6)
        p.zero_contact.value = True
        p.zero_acc.value = True
        assert policy.cfg.zero_contact and policy.cfg.zero_acc
        assert p.policy_config()["zero_contact"] is True
        n = len(policy.records)
        while len(policy.records) == n:                     # until the next replan
            p.step_button.click()
        pk = policy.records[-1].package                     # sampled with the package zeroed
        np.testing.assert_array_equal(pk["c_wrench"], 0.0)
        p.model.value = "expert"
        assert p.session.policy == "expert" and p.zero_contact.disabled and p.session.time == 0.0
    finally:
        p.shutdown()




def test_a_task_registered_after_import_is_in_the_task_list(server, tmp_path, block_task):
    with registered(block_task):
        p = panel("block", 101, "expert", checkpoints=tmp_path, server=server, run_steps=1)
        try:
            assert list(p.task.options) == list(schema.TASKS) and p.task.options[-1] == "block"
            p.step_button.click()
            assert p.session.env.task == "block" and p.session.n_steps == 1
        finally:
            p.shutdown()
    assert "block" not in schema.TASKS
