"""Typed configs for every component and the named profiles ``ci``, ``quick``, ``standard``, ``paper``.

One configuration tree: :class:`ExperimentConfig` holds every section (sim, collect, window,
model, pretrain, train, distill, policy, eval, baseline, locator, readout, bc, dagger), each setting is
defined once, and :data:`PROFILES` is the one profile table.  One code path: a profile only
changes sizes and counts.  ``get_profile(name)`` returns a fresh :class:`ExperimentConfig`;
``ExperimentConfig.replace(section, **kw)`` derives a variant without mutating the original and
``ExperimentConfig.override(["model.lora_rank=8"])`` applies the command line's ``--set`` items.

The modules follow the paper: :mod:`~hapticwam.configs.sim` (rig, collection, windows),
:mod:`~hapticwam.configs.model` (the network), :mod:`~hapticwam.configs.train` (every training
schedule), :mod:`~hapticwam.configs.policy` (the replan loop and the evaluation),
:mod:`~hapticwam.configs.profiles` (the tree and the profiles); this package re-exports their
public names.  It sits at the base of the library: it imports only :mod:`hapticwam.data.schema`
and :mod:`hapticwam.data.tasks` (the evaluation starts per task and profile).
"""
from hapticwam.configs.model import LOCATOR_FRAMES, ModelConfig
from hapticwam.configs.policy import CHUNK, LEGACY_MODEL_KEYS, VETO_SOURCES, EvalConfig, PolicyConfig
from hapticwam.configs.profiles import PROFILES, QUICK_LR, ExperimentConfig, get_profile
from hapticwam.configs.sim import CollectConfig, SimConfig, WindowConfig, with_recorded_defaults
from hapticwam.configs.train import (DP_SIZE_NAMES, BCTrainConfig, DaggerConfig, DistillConfig, DPTrainConfig, LocatorTrainConfig,
                                     PretrainConfig, ReadoutTrainConfig, TrainConfig)

__all__ = ["BCTrainConfig", "CHUNK", "CollectConfig", "DP_SIZE_NAMES", "DaggerConfig", "DPTrainConfig", "DistillConfig",
           "EvalConfig", "ExperimentConfig", "LEGACY_MODEL_KEYS", "LOCATOR_FRAMES", "LocatorTrainConfig",
           "ModelConfig", "PROFILES", "PolicyConfig", "PretrainConfig", "QUICK_LR", "ReadoutTrainConfig",
           "SimConfig", "TrainConfig", "VETO_SOURCES", "WindowConfig", "get_profile", "with_recorded_defaults"]
