"""The shared training loop: backbone pretraining, the teacher, the student and the Diffusion Policy.

    trainer = Trainer(model, [{"params": lora, "lr": 1e-4}, {"params": new, "lr": 3e-4}],
                      steps=20000, warmup=500, ema_decay=0.999, out_dir=..., kind="teacher",
                      config=cfg.to_dict(), normalizers=stats)
    result = trainer.fit(next_batch, eval_fn)     # {"step", "metrics", "eval"}

Contract: ``model.forward(batch) -> (loss, metrics)``; ``next_batch(step)`` returns the batch of
global ``step``, deterministic, so a resumed run sees the same data and ends with the same weights
as an uninterrupted one.  Under ``torchrun`` with ``WORLD_SIZE > 1`` the model is wrapped in DDP
(:mod:`hapticwam.train.ddp`) and only rank 0 writes files or shows the progress bar.
"""
from __future__ import annotations

import json
import math
import random
import shutil
import time
import warnings
from contextlib import nullcontext
from pathlib import Path
from typing import Callable

import numpy as np
import torch
from torch import nn
from tqdm.auto import tqdm

from hapticwam.train import ddp
from hapticwam.checkpoint import (STATE_DIR, CheckpointError, cpu_state_dict, has_train_state, load_into,
                                        load_train_state, read_checkpoint_config, save_checkpoint, to_jsonable)
from hapticwam.train.ema import EMA
from hapticwam.train.schedule import make_scheduler
from hapticwam.fileio import write_text

METRICS_FILE = "metrics.jsonl"
STATE_FORMAT = 1
BF16_MODES = (True, False, "auto", "always")


# --- helpers -------------------------------------------------------------------------------
def cpu_supports_bf16() -> bool:
    """Native bfloat16 matmuls on this CPU (AVX512-BF16 or AMX)."""
    cpu = torch.cpu
    checks = [getattr(cpu, n, None) for n in ("_is_avx512_bf16_supported", "_is_amx_tile_supported")]
    return any(bool(c()) for c in checks if c is not None)


def autocast_dtype(device: torch.device, bf16) -> torch.dtype | None:
    """bfloat16 where autocast is used on ``device`` for the ``bf16`` mode, else None.

    ``True`` / ``"auto"``: on CUDA devices that support it; float32 on the CPU, where bf16 measured
    slower for the DiT (2-core Xeon with AMX, torch 2.13, tiny DiT + LoRA, batch 8 x 224 tokens, one
    thread: 0.41 s per update in float32, 0.53 s with bf16 autocast; the VAE alone was faster in
    bf16, 0.19 vs 0.30 s).  ``"always"`` also autocasts on a CPU with native bf16 (AVX512-BF16 /
    AMX); ``False`` never does.
    """
    if bf16 not in BF16_MODES:
        raise ValueError(f"bf16 must be one of {BF16_MODES}, got {bf16!r}")
    if bf16 is False:
        return None
    if device.type == "cuda":
        return torch.bfloat16 if torch.cuda.is_bf16_supported() else None
    if device.type == "cpu" and bf16 == "always":
        return torch.bfloat16 if cpu_supports_bf16() else None
    return None


def move_to(obj, device: torch.device):
    """Tensors inside nested dicts / lists / tuples moved to ``device``; other values unchanged."""
    if isinstance(obj, torch.Tensor):
        return obj.to(device, non_blocking=True)
    if isinstance(obj, dict):
        return {k: move_to(v, device) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return type(obj)(move_to(v, device) for v in obj)
    return obj


def scalar_metrics(metrics: dict, where: str) -> dict[str, float]:
    """``{name: float}`` from floats / ints / bools / one-element tensors; TypeError names a bad key."""
    if not isinstance(metrics, dict):
        raise TypeError(f"{where}: metrics must be a dict, got {type(metrics).__name__}")
    out = {}
    for k, v in metrics.items():
        if isinstance(v, torch.Tensor):
            if v.numel() != 1:
                raise TypeError(f"{where}: metric {k!r} is a tensor of shape {tuple(v.shape)}, expected a scalar")
            v = v.detach().float().item()
        elif isinstance(v, (bool, int, float, np.number)):
            v = float(v)
        else:
            raise TypeError(f"{where}: metric {k!r} has type {type(v).__name__}, expected a float or 0-d tensor")
        out[str(k)] = v
    return out


def capture_rng(device: torch.device) -> dict:
    keys, pos, has_gauss, cached = np.random.get_state()[1:]
    st = {"torch": torch.get_rng_state(), "python": random.getstate(),
          "numpy": {"keys": torch.from_numpy(keys.astype(np.int64)), "pos": int(pos),
                    "has_gauss": int(has_gauss), "cached": float(cached)}}
    if device.type == "cuda":
        st["cuda"] = torch.cuda.get_rng_state(device)
    return st


def restore_rng(st: dict, device: torch.device) -> None:
    torch.set_rng_state(st["torch"])
    random.setstate(st["python"])
    n = st["numpy"]
    np.random.set_state(("MT19937", n["keys"].numpy().astype(np.uint32), n["pos"], n["has_gauss"], n["cached"]))
    if device.type == "cuda" and "cuda" in st:
        torch.cuda.set_rng_state(st["cuda"], device)


def seed_everything(seed: int) -> None:
    torch.manual_seed(seed)
    np.random.seed(seed % 2**32)
    random.seed(seed)


def _positive(name: str, v: int) -> None:
    if not isinstance(v, int) or v < 1:
        raise ValueError(f"Trainer.{name} must be an integer >= 1, got {v!r}")


# --- the trainer ---------------------------------------------------------------------------
class Trainer:
    """One training run into ``out_dir``: per update AdamW over ``param_groups`` (each with its own
    ``"lr"``, optional ``"weight_decay"`` and ``"name"``), linear warm-up + cosine decay
    (:mod:`hapticwam.train.schedule`), gradient-norm clipping and an EMA update
    (:mod:`hapticwam.train.ema`; :attr:`ema_model` holds the deployed weights).  Metrics are floats
    or 0-d tensors; torch tensors in the batch (nested in dicts / lists / tuples) are moved to the
    training device, anything else is passed through.  Under DDP draw a per-rank batch with
    :func:`hapticwam.train.ddp.step_rng`.
    """
    def __init__(self, model: nn.Module, param_groups: list[dict], steps: int, warmup: int,
                 ema_decay: float, out_dir: str | Path, kind: str, config: dict,
                 normalizers: dict, grad_clip: float = 1.0, weight_decay: float = 0.01,
                 bf16: bool | str = True, log_every: int = 10, ckpt_every: int = 500, seed: int = 0,
                 desc: str = "train", *, ema_warmup: bool = True,
                 device: str | torch.device | None = None, progress: bool = True,
                 find_unused_parameters: bool = False):
        for name, v in (("steps", steps), ("log_every", log_every), ("ckpt_every", ckpt_every)):
            _positive(name, v)
        if not isinstance(warmup, int) or not 0 <= warmup <= steps:
            raise ValueError(f"Trainer.warmup must be an integer in [0, steps={steps}], got {warmup!r}")
        if not isinstance(kind, str) or not kind:
            raise ValueError(f"Trainer.kind must be a non-empty string, got {kind!r}")
        self.steps, self.warmup, self.kind = steps, warmup, kind
        self.out_dir = Path(out_dir)
        self.config, self.normalizers = config, normalizers
        self.grad_clip, self.log_every, self.ckpt_every = float(grad_clip), log_every, ckpt_every
        self.seed, self.desc, self.progress = int(seed), desc, progress

        self.dist = ddp.setup_distributed(device)
        self.device = self.dist.device
        self.amp_dtype = autocast_dtype(self.device, bf16)
        self.model = model.to(self.device)
        groups = self._check_groups(model, param_groups, weight_decay)
        self._trainable = [p for g in groups for p in g["params"]]
        self.optimizer = torch.optim.AdamW(groups, lr=groups[0]["lr"], weight_decay=weight_decay)
        self.scheduler = make_scheduler(self.optimizer, warmup, steps)
        self.wrapped = ddp.wrap(self.model, self.dist, find_unused_parameters)   # broadcasts rank 0's weights
        self.ema = EMA(self.model, ema_decay, warmup=ema_warmup)
        self.step = 0
        self.last_metrics: dict[str, float] = {}
        self.last_eval: dict[str, float] = {}
        self._acc: dict = {"n": 0, "sums": {}, "t": 0.0}
        self._elapsed = 0.0

    @property
    def ema_model(self) -> nn.Module:
        """The EMA copy of the model: the deployed weights, saved in every checkpoint."""
        return self.ema.module

    @property
    def is_main(self) -> bool:
        return self.dist.is_main

    # --- set-up checks -------------------------------------------------------------------
    @staticmethod
    def _check_groups(model: nn.Module, param_groups, weight_decay: float) -> list[dict]:
        if not param_groups:
            raise ValueError("Trainer.param_groups is empty: pass [{'params': [...], 'lr': ...}, ...]")
        names = {id(p): n for n, p in model.named_parameters()}
        seen: dict[int, int] = {}
        groups = []
        for i, g in enumerate(param_groups):
            if not isinstance(g, dict) or "params" not in g or "lr" not in g:
                raise ValueError(f"Trainer.param_groups[{i}] must be a dict with 'params' and 'lr', got {g!r:.120}")
            params = list(g["params"])
            if not params:
                raise ValueError(f"Trainer.param_groups[{i}] ({g.get('name', i)!r}) has no parameters")
            for p in params:
                if id(p) not in names:
                    raise ValueError(f"Trainer.param_groups[{i}] holds a parameter of shape {tuple(p.shape)} "
                                     f"that is not in the model")
                if not p.requires_grad:
                    raise ValueError(f"Trainer.param_groups[{i}]: parameter {names[id(p)]!r} is frozen "
                                     f"(requires_grad=False)")
                if id(p) in seen:
                    raise ValueError(f"parameter {names[id(p)]!r} is in param_groups {seen[id(p)]} and {i}")
                seen[id(p)] = i
            groups.append({**g, "params": params, "lr": float(g["lr"]),
                           "weight_decay": float(g.get("weight_decay", weight_decay))})
        orphans = [n for n, p in model.named_parameters() if p.requires_grad and id(p) not in seen]
        if orphans:
            raise ValueError(f"{len(orphans)} trainable parameters are in no param group (e.g. {orphans[:5]}); "
                             f"freeze them (requires_grad_(False)) or add them to a group")
        return groups

    # --- state ---------------------------------------------------------------------------
    def _train_state(self, rng_all: list[dict]) -> dict:
        return {"format": STATE_FORMAT, "kind": self.kind, "step": self.step, "steps": self.steps,
                "world_size": self.dist.world_size, "model": cpu_state_dict(self.model),
                "optimizer": self.optimizer.state_dict(), "scheduler": self.scheduler.state_dict(),
                "ema": self.ema.state_dict(), "rng": rng_all, "log": self._acc,
                "last_metrics": self.last_metrics, "last_eval": self.last_eval, "elapsed": self._elapsed}

    def save(self) -> None:
        """Checkpoint now (all ranks call it; rank 0 writes)."""
        rng_all = ddp.all_gather_object(capture_rng(self.device))
        if self.is_main:
            extra = {"step": self.step, "steps": self.steps, "desc": self.desc, "metrics": self.last_metrics,
                     "eval": self.last_eval, "world_size": self.dist.world_size, "device": str(self.device),
                     "autocast": str(self.amp_dtype) if self.amp_dtype else None}
            save_checkpoint(self.out_dir, self.ema_model, self.kind, self.config, self.normalizers, extra,
                            train_state=self._train_state(rng_all))
        ddp.barrier()

    def _restore(self) -> int:
        where = self.out_dir
        st = load_train_state(where, expected_kind=self.kind)
        if st.get("format") != STATE_FORMAT or st.get("kind") != self.kind:
            raise CheckpointError(f"{where}: training state has format {st.get('format')!r} / kind "
                                  f"{st.get('kind')!r}, expected {STATE_FORMAT} / {self.kind!r}")
        if st["steps"] != self.steps:
            raise CheckpointError(f"{where}: saved run was planned for {st['steps']} steps, this one for "
                                  f"{self.steps}; the cosine schedule would differ (use the same steps or a "
                                  f"new out_dir)")
        if st["world_size"] != self.dist.world_size:
            raise CheckpointError(f"{where}: saved with {st['world_size']} ranks, resumed with "
                                  f"{self.dist.world_size}; resume with the same number of ranks")
        self._check_same_config(where)
        load_into(self.model, st["model"], f"{where} (training state)")
        self.optimizer.load_state_dict(st["optimizer"])
        self.scheduler.load_state_dict(st["scheduler"])
        self.ema.load_state_dict(st["ema"])
        restore_rng(st["rng"][self.dist.rank], self.device)
        self.step = int(st["step"])
        self._acc = st["log"]
        self.last_metrics, self.last_eval = dict(st["last_metrics"]), dict(st["last_eval"])
        self._elapsed = float(st["elapsed"])
        if self.is_main:
            self._truncate_metrics(self.step)
        ddp.barrier()
        return self.step

    def _check_same_config(self, where: Path) -> None:
        """The run being resumed was started with this config: same profile, data (the dataset's
        manifest fingerprint where the caller records it) and settings.  A key only one side
        has (a field added by a newer version of the code) is not a difference, except where a config
        that predates a field had a meaning for it (``configs.with_recorded_defaults``: ``sim.physics``)."""
        from hapticwam.configs import with_recorded_defaults
        from hapticwam.data.manifest import first_difference
        stored = with_recorded_defaults(read_checkpoint_config(where, self.kind)["config"])
        diff = first_difference(stored, to_jsonable(self.config, "config"), missing_ok=True)
        if diff is not None:
            raise CheckpointError(f"{where}: resume refused: the saved run has another config ({diff}); resume "
                                  f"with the same profile, data and settings, or train into a new directory")

    def _fresh(self) -> int:
        seed_everything(ddp.rank_seed(self.seed, self.dist.rank))
        if self.is_main:
            self.out_dir.mkdir(parents=True, exist_ok=True)
            (self.out_dir / METRICS_FILE).write_text("")
            if (self.out_dir / STATE_DIR).exists():
                shutil.rmtree(self.out_dir / STATE_DIR)
        ddp.barrier()
        return 0

    # --- logging -------------------------------------------------------------------------
    def _truncate_metrics(self, step: int) -> None:
        """Keep the log lines up to the resumed ``step``; a line torn by a kill (unparsable, or
        without a step) is dropped with a warning."""
        path = self.out_dir / METRICS_FILE
        if not path.is_file():
            return
        keep, torn = [], 0
        for ln in path.read_text().splitlines():
            if not ln.strip():
                continue
            try:
                rec = json.loads(ln)
                s = rec.get("step") if isinstance(rec, dict) else None
            except json.JSONDecodeError:
                s = None
            if not isinstance(s, int):
                torn += 1
            elif s <= step:
                keep.append(ln)
        if torn:
            warnings.warn(f"{path}: dropped {torn} torn line(s) (a run killed while writing)", stacklevel=3)
        write_text(path, "".join(ln + "\n" for ln in keep))

    def _write_record(self, record: dict) -> None:
        if self.is_main and record:
            with open(self.out_dir / METRICS_FILE, "a") as f:
                f.write(json.dumps(record) + "\n")

    def _accumulate(self, metrics: dict[str, float], seconds: float) -> None:
        self._acc["n"] += 1
        self._acc["t"] += seconds
        for k, v in metrics.items():
            self._acc["sums"][k] = self._acc["sums"].get(k, 0.0) + v

    def _log_record(self, lrs: list[float]) -> dict:
        parts = ddp.all_gather_object((self._acc["n"], self._acc["sums"]))
        n = sum(p[0] for p in parts)
        keys = sorted({k for p in parts for k in p[1]})
        means = {k: sum(p[1].get(k, 0.0) for p in parts) / n for k in keys}
        rec = {"step": self.step, "lr": lrs[0]}
        if len(lrs) > 1:
            for i, (g, lr) in enumerate(zip(self.optimizer.param_groups, lrs)):
                rec[f"lr/{g.get('name', i)}"] = lr
        rec.update(means)
        rec["steps_per_s"] = self._acc["n"] / max(self._acc["t"], 1e-9)
        rec["time"] = self._elapsed
        self.last_metrics = {k: v for k, v in rec.items() if k not in ("step", "time")}
        self._acc = {"n": 0, "sums": {}, "t": 0.0}
        return rec

    def _evaluate(self, eval_fn) -> dict:
        result: dict = {}
        if self.is_main:
            devices = [self.device] if self.device.type == "cuda" else []
            np_state, py_state = np.random.get_state(), random.getstate()
            was_training = self.ema_model.training
            self.ema_model.eval()
            with torch.random.fork_rng(devices=devices), torch.no_grad():
                out = eval_fn(self.ema_model)
            np.random.set_state(np_state)
            random.setstate(py_state)
            self.ema_model.train(was_training)
            result = scalar_metrics(out or {}, f"{self.desc}: eval_fn at step {self.step}")
        result = ddp.broadcast_object(result)
        self.last_eval = result
        return {f"eval/{k}": v for k, v in result.items()}

    # --- the loop ------------------------------------------------------------------------
    def _autocast(self):
        if self.amp_dtype is None:
            return nullcontext()
        return torch.autocast(self.device.type, dtype=self.amp_dtype)

    def fit(self, next_batch: Callable[[int], dict], eval_fn: Callable[[nn.Module], dict] | None = None,
            eval_every: int = 500, resume: bool = False) -> dict:
        """Train to ``steps`` updates; returns ``{"step", "metrics", "eval"}`` (last logged values).

        Every ``log_every`` updates one JSON line goes to ``out_dir/metrics.jsonl`` (step, lr per
        group, loss, every metric averaged over the interval and over ranks, grad_norm, steps_per_s,
        time = training seconds so far); every ``eval_every`` updates ``eval_fn(ema_model)`` runs
        (rank 0, under ``torch.no_grad()``, with the RNG state forked so evaluation never changes
        the training trajectory) and its results enter the same line with ``"eval/"`` prefixes.
        Every ``ckpt_every`` updates and at the end the EMA weights are saved with
        :func:`hapticwam.checkpoint.save_checkpoint` together with the training state (raw weights,
        optimizer, scheduler, EMA, step, every rank's RNG states, log accumulators).
        ``resume=True`` continues from that state; it refuses (:class:`CheckpointError`) a run whose
        stored config differs from this one (profile, data, settings) and drops a ``metrics.jsonl``
        line torn by a kill.  A fresh run removes a previous ``out_dir/state/`` so it can never be
        resumed by mistake.
        """
        _positive("eval_every", eval_every)
        if resume and has_train_state(self.out_dir):
            start = self._restore()
        else:
            if resume:
                warnings.warn(f"{self.out_dir}: resume requested but there is no training state "
                              f"({STATE_DIR}/); starting from step 0", stacklevel=2)
            start = self._fresh()
        bar = tqdm(total=self.steps, initial=start, desc=self.desc, unit="step", dynamic_ncols=True,
                   disable=not (self.is_main and self.progress), mininterval=0.5)
        try:
            for s in range(start, self.steps):
                self._train_step(s, next_batch)
                lrs = self._last_lrs
                record = {}
                if self.step % self.log_every == 0 or self.step == self.steps:
                    record.update(self._log_record(lrs))
                if eval_fn is not None and (self.step % eval_every == 0 or self.step == self.steps):
                    record = {"step": self.step, **record, **self._evaluate(eval_fn)}
                    record.setdefault("time", self._elapsed)
                self._write_record(record)
                bar.update(1)
                bar.set_postfix(loss=f"{self._last_loss:.4g}", refresh=False)
                if self.step % self.ckpt_every == 0 or self.step == self.steps:
                    self.save()
        finally:
            bar.close()
        return {"step": self.step, "metrics": dict(self.last_metrics), "eval": dict(self.last_eval)}

    def _train_step(self, s: int, next_batch) -> None:
        t0 = time.perf_counter()
        batch = move_to(next_batch(s), self.device)
        self.model.train()
        with self._autocast():
            out = self.wrapped(batch)
        if not (isinstance(out, (tuple, list)) and len(out) == 2):
            raise TypeError(f"{self.desc}: model.forward(batch) must return (loss, metrics), got "
                            f"{type(out).__name__}")
        loss, metrics = out
        metrics = scalar_metrics(metrics, f"{self.desc}: model metrics at step {s}")
        loss_v = float(loss.detach().float())
        if not math.isfinite(loss_v):
            raise FloatingPointError(f"{self.desc}: non-finite loss {loss_v} at step {s} (metrics {metrics})")
        self.optimizer.zero_grad(set_to_none=True)
        loss.backward()
        max_norm = self.grad_clip if self.grad_clip > 0 else float("inf")
        gnorm = float(torch.nn.utils.clip_grad_norm_(self._trainable, max_norm))
        if not math.isfinite(gnorm):
            raise FloatingPointError(f"{self.desc}: non-finite gradient norm at step {s} (loss {loss_v})")
        self._last_lrs = [g["lr"] for g in self.optimizer.param_groups]
        self.optimizer.step()
        self.scheduler.step()
        self.ema.update(self.model)
        self.step = s + 1
        self._last_loss = loss_v
        seconds = time.perf_counter() - t0
        self._elapsed += seconds
        self._accumulate({**metrics, "loss": loss_v, "grad_norm": gnorm}, seconds)
