"""The experiment: :class:`ExperimentConfig` (every section), the one profile table
:data:`PROFILES` (``ci``, ``quick``, ``standard``, ``paper``), :func:`get_profile` and the
command line's ``--set section.field=value`` overrides (:meth:`ExperimentConfig.override`)."""
from __future__ import annotations

import dataclasses
import json
from dataclasses import dataclass, field
from typing import Mapping

from hapticwam.configs.model import ModelConfig
from hapticwam.configs.policy import EvalConfig, PolicyConfig
from hapticwam.configs.sim import CollectConfig, SimConfig, WindowConfig
from hapticwam.configs.train import (BCTrainConfig, DaggerConfig, DistillConfig, DPTrainConfig, LocatorTrainConfig,
                                     PretrainConfig, ReadoutTrainConfig, TrainConfig)
from hapticwam.data.tasks import eval_seeds


@dataclass(frozen=True)
class ExperimentConfig:
    """Every section of one experiment (module docstring of :mod:`hapticwam.configs`)."""
    name: str
    sim: SimConfig = field(default_factory=SimConfig)
    collect: CollectConfig = field(default_factory=CollectConfig)
    window: WindowConfig = field(default_factory=WindowConfig)
    model: ModelConfig = field(default_factory=ModelConfig)
    pretrain: PretrainConfig = field(default_factory=PretrainConfig)
    train: TrainConfig = field(default_factory=TrainConfig)
    distill: DistillConfig = field(default_factory=DistillConfig)
    policy: PolicyConfig = field(default_factory=PolicyConfig)       # the deployed replan loop
    eval: EvalConfig = field(default_factory=EvalConfig)             # closed-loop evaluation
    baseline: DPTrainConfig = field(default_factory=DPTrainConfig)   # the Diffusion Policy baseline
    locator: LocatorTrainConfig = field(default_factory=LocatorTrainConfig)   # beyond the paper:
    readout: ReadoutTrainConfig = field(default_factory=ReadoutTrainConfig)   # the main job's extra
    bc: BCTrainConfig = field(default_factory=BCTrainConfig)                  # stages, the ladder's rungs
    dagger: DaggerConfig = field(default_factory=DaggerConfig)               # and DAgger on the grip

    def replace(self, section: str | None = None, **changes) -> "ExperimentConfig":
        """A copy with ``changes`` applied to ``section`` (or to top-level fields)."""
        if section is None:
            return dataclasses.replace(self, **changes)
        if not hasattr(self, section):
            raise ValueError(f"ExperimentConfig has no section {section!r}")
        return dataclasses.replace(self, **{section: dataclasses.replace(getattr(self, section), **changes)})

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)

    def override(self, items) -> "ExperimentConfig":
        """A copy with ``["section.field=value", ...]`` applied (``--set``): the value is parsed as
        JSON where it parses (``8``, ``true``, ``[48, 36]``, ``null``), else kept as a string, and
        checked by the section's own ``__post_init__``; a bad item is a one-line
        :class:`~hapticwam.errors.UsageError` naming it."""
        from hapticwam.errors import UsageError
        changes: dict[str, dict] = {}
        given: dict[str, list[str]] = {}
        for item in items:
            section, name, value = self._parse_override(item)
            changes.setdefault(section, {})[name] = value
            given.setdefault(section, []).append(item)
        cfg = self
        for section, kw in changes.items():          # a section is checked once, with all its items
            try:
                cfg = cfg.replace(section, **kw)
            except (ValueError, TypeError) as e:
                what = " ".join(f"--set {i!r}" for i in given[section])
                raise UsageError(f"{what}: {' '.join(str(e).split())}") from None
        return cfg

    def _parse_override(self, item: str) -> tuple[str, str, object]:
        from hapticwam.errors import UsageError
        sections = [f.name for f in dataclasses.fields(self) if f.name != "name"]
        key, sep, raw = str(item).partition("=")
        section, dot, name = key.strip().partition(".")
        if not (sep and dot and name):
            raise UsageError(f"--set {item!r}: expected SECTION.FIELD=VALUE, e.g. model.lora_rank=8")
        if section not in sections:
            raise UsageError(f"--set {item!r}: no section {section!r}; expected one of {sections}")
        sub = getattr(self, section)
        fields = [f.name for f in dataclasses.fields(sub)]
        if name not in fields:
            raise UsageError(f"--set {item!r}: {type(sub).__name__} has no field {name!r}; expected one of {fields}")
        try:
            value = json.loads(raw)
        except ValueError:
            value = raw
        value = _typed(getattr(sub, name), value)
        if value is _BAD:
            raise UsageError(f"--set {item!r}: {section}.{name} expects a {type(getattr(sub, name)).__name__}, "
                             f"got {raw!r}")
        return section, name, value


_BAD = object()


def _typed(current, value):
    """``value`` (parsed JSON) in the type of the field's ``current`` value, or ``_BAD``."""
    if current is None or value is None:
        return value
    if isinstance(current, bool):
        return value if isinstance(value, bool) else _BAD
    if isinstance(current, int):
        return value if isinstance(value, int) and not isinstance(value, bool) else _BAD
    if isinstance(current, float):
        return float(value) if isinstance(value, (int, float)) and not isinstance(value, bool) else _BAD
    if isinstance(current, str):
        return value if isinstance(value, str) else str(value)
    if isinstance(current, tuple):
        return tuple(value) if isinstance(value, list) else _BAD
    if isinstance(current, Mapping):
        if not isinstance(value, dict):
            return _BAD
        return {k: tuple(v) if isinstance(v, list) else v for k, v in value.items()}
    return value


def _ci() -> ExperimentConfig:
    return ExperimentConfig(
        name="ci",
        collect=CollectConfig(nominal=2, failures=1, seed=0, workers=1),
        pretrain=PretrainConfig(vae_steps=20, vae_batch=4, backbone_steps=20, backbone_batch=4),
        train=TrainConfig(steps=12, batch_size=2, warmup=2, log_every=2, eval_every=6, ckpt_every=6,
                          eval_batches=1, finetune_steps=4),
        distill=DistillConfig(steps=8, batch_size=2, warmup=2, log_every=2, eval_every=4, ckpt_every=4,
                              teacher_flow_steps=2),
        # tests / nbval: 2 Euler steps per replan, two starts per task, 3 s episodes
        policy=PolicyConfig(flow_steps=2),
        eval=EvalConfig(seeds=eval_seeds("ci"), episode_seconds=3.0, ablation_starts=2, probe_episodes=3),
        baseline=DPTrainConfig(steps=40, batch_size=8, lr=1e-3, warmup=4, ema_decay=0.99, log_every=5, eval_every=20,
                               ckpt_every=20, eval_batches=2, eval_batch_size=8, norm_windows=64),
        locator=LocatorTrainConfig(steps=30),
        readout=ReadoutTrainConfig(steps=40, windows_per_episode=4, max_episodes=4),
        bc=BCTrainConfig(steps=50),
        dagger=DaggerConfig(rounds=1, seeds_per_task=1),       # so the ci pipeline runs the DAgger stages
    )


# The quick profile trains 50x fewer teacher updates (400) and 5x fewer HID updates (200) than
# the paper.  Measured on the quick dataset (48 validation windows, sampled chunk MSE vs
# repeating the last action, 3.08e-5): at the paper's learning rates (1e-4 LoRA / 3e-4 new
# modules) 400 updates gave 3.08e-5 (no better); 5e-4 / 1.5e-3 2.90e-5; 2e-3 for both groups
# 2.83e-5; and with the training noise levels shifted towards high noise (tau_logit_mean 1)
# 2.76e-5 and event macro-F1 0.66 (vs 0.16 at the paper's rates).  The paper profile keeps the
# paper's rates and the SD3 / Cosmos noise-level distribution.
QUICK_LR = 2e-3


# Since session 13 the quick profile (the main job) trains the recipe that places (README, sessions
# 6-12): 40 demonstrations per task, pose targets instead of residuals, the start-frame object
# locator, the state FiLM and start windows -- at the quick profile's update counts -- and the main
# job fits an action readout on each frozen WAM (hapticwam.train.readout).
QUICK_MODEL = dict(tau_logit_mean=1.0)    # the standard profile's model keeps only this
# 4 Euler steps per replan and offline (the paper gives no count): a quick evaluation is ~120 trials
QUICK_FLOW_STEPS = 4


def _quick() -> ExperimentConfig:
    return ExperimentConfig(
        name="quick",
        collect=CollectConfig(nominal=40, failures=3, seed=0, workers=2),
        window=WindowConfig(windows_per_episode=32, anchor_tail_s=0.2, start_windows=10, start_span_s=1.5),
        model=ModelConfig(**QUICK_MODEL, action_repr="target", object_locator=True, locator_frame="start",
                          state_film=True),
        pretrain=PretrainConfig(vae_steps=400, vae_batch=4, backbone_steps=500, backbone_batch=8),
        train=TrainConfig(steps=400, batch_size=8, lr_lora=QUICK_LR, lr_new=QUICK_LR, warmup=40, log_every=10,
                          eval_every=200, ckpt_every=100, eval_batches=6, finetune_steps=100,
                          offline_flow_steps=QUICK_FLOW_STEPS),
        distill=DistillConfig(steps=200, batch_size=8, lr_lora=QUICK_LR, lr_new=QUICK_LR, warmup=20,
                              eval_every=100, ckpt_every=100),
        policy=PolicyConfig(flow_steps=QUICK_FLOW_STEPS),
        # the README's main job: half the paper's starts, full-length episodes
        eval=EvalConfig(seeds=eval_seeds("quick"), ablation_starts=5),
        baseline=DPTrainConfig(),
        # the main job's budgets for its locator and readout stages
        locator=LocatorTrainConfig(steps=1500),
        readout=ReadoutTrainConfig(steps=4000, windows_per_episode=32),
        bc=BCTrainConfig(steps=4000),
        # DAgger on the grip stays off: at these sizes one round of 20 starts per task took the 60 ladder
        # starts from 12 / 17 / 10 placed (teacher / student / action-only) to 7 / 18 / 5, two rounds to
        # 8 / 12 / 4; one round of 100 starts per task took the teacher to 21/60 but costs ~23 min per WAM
        # and was not measured on the students (README, *Session 19*); ``--set dagger.rounds=N`` runs it
        dagger=DaggerConfig(rounds=0, seeds_per_task=20),
    )


# The standard profile: what the learning ladder showed the WAMs need to act in closed loop, on
# 2 CPU cores in under two hours.  More demonstrations (40 nominal per task, ~1 s each), anchors
# that cover whole demonstrations (32 per episode, up to the end: release and retreat included),
# action frames that carry pose targets relative to the commanded pose instead of residuals
# against the last action, 5x the quick profile's teacher updates and 2x its HID updates.
# ModelConfig.object_locator (a pretrained object locator's estimate in the proprio frame) stays
# off: in session 5 a standard teacher with it placed 1/60 (the shipped one without it 0/60) and
# its grasp points still did not follow the object (tracking slope -0.02; the learning ladder).
def _standard() -> ExperimentConfig:
    q = _quick()
    return ExperimentConfig(
        name="standard",
        collect=CollectConfig(nominal=40, failures=3, seed=0, workers=2),
        window=WindowConfig(windows_per_episode=32, anchor_tail_s=0.2),
        model=ModelConfig(**QUICK_MODEL, action_repr="target"),
        pretrain=q.pretrain,
        train=dataclasses.replace(q.train, steps=2000, warmup=100, eval_every=500, ckpt_every=250),
        distill=dataclasses.replace(q.distill, steps=400, warmup=40, eval_every=200, ckpt_every=100),
        policy=q.policy,
        # the learning ladder's protocol: 20 starts on every task, 14 s episodes
        eval=EvalConfig(seeds=eval_seeds("standard"), ablation_starts=10),
        # the same model, 4000 updates (DP trains thousands of epochs; 1500 updates at batch 16 are
        # ~4 passes over the standard dataset's windows)
        baseline=DPTrainConfig(steps=4000, eval_every=1000, ckpt_every=500),
        locator=LocatorTrainConfig(steps=3000),
        readout=ReadoutTrainConfig(steps=4000),
        bc=BCTrainConfig(steps=4000),
        dagger=q.dagger,
    )


def _paper() -> ExperimentConfig:
    return ExperimentConfig(
        name="paper",
        collect=CollectConfig(nominal=250, failures=35, seed=0, workers=8),
        model=ModelConfig(dit_size="small"),
        # the paper's protocol: 20 / 20 / 10 starts, ten ablation starts, every validation episode;
        # DP: 100,000 updates at batch 64, all parameters from scratch (263.0 M there, 265.0 M here)
        eval=EvalConfig(seeds=eval_seeds("paper")),
        baseline=DPTrainConfig(size="paper", steps=100_000, batch_size=64, lr=1e-4, warmup=500, ema_decay=0.9999,
                               log_every=50, eval_every=5000, ckpt_every=5000, eval_batches=16, eval_batch_size=16,
                               norm_windows=4096),
        locator=LocatorTrainConfig(steps=10000),
        readout=ReadoutTrainConfig(steps=4000),
        bc=BCTrainConfig(steps=20000),
    )


PROFILES = {"ci": _ci, "quick": _quick, "standard": _standard, "paper": _paper}


def get_profile(name: str) -> ExperimentConfig:
    if name not in PROFILES:
        from hapticwam.errors import UsageError
        raise UsageError(f"unknown profile {name!r}; expected one of {sorted(PROFILES)}")
    return PROFILES[name]()
