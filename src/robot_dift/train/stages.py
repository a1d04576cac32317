"""Stage I and Stage II (paper S5.1) as one job on the step runner, on accelerate.

Stage I  (teacher-anchored adaptation): L = L_policy + lambda(t) L_align (Eq. 4); the encoder, the
         projection heads, S2-FPN/readout and the policy head train; the Teacher is frozen.
Stage II (downstream policy learning): the encoder is frozen (unless it trains from scratch, as
         Diffusion Policy's ResNet does); the readout (optionally initialised from the Stage I
         export) and the diffusion policy train. L = L_policy.
The stages differ only in what is frozen and which loss terms run; both call the policy's own
`compute_loss`, and the step runner (`train.runner`) does the rest.

One process (CPU or GPU):
    robot-dift train stage1 --data demos.hdf5 --out runs/stage1
Two CPU processes (gloo; e.g. to check a multi-process setup):
    accelerate launch --multi_gpu --num_processes 2 -m robot_dift.cli train stage1 ...
One node, 8 GPUs, global batch 256 (32 per GPU): the paper's Stage I is the paper preset's default
    accelerate launch --multi_gpu --num_processes 8 -m robot_dift.cli train stage1 --preset paper \\
        --data droid_lerobot/ --out runs/stage1
Fewer GPUs, same global batch: add --grad-accum 2 (or 4 ...). Multi-node: accelerate launch
--num_machines N --machine_rank R --main_process_ip HOST --main_process_port PORT ... (same args).

Determinism and scale: the global batch of optimiser step t is a pure function of (seed, t), and
every random draw (tau, eps for z_tau, the policy's noise and diffusion step, a stochastic
encoder's noise) is keyed by (seed, t, sample index) (`robot_dift.rng`). So one step gives the same
update however the global batch is split over processes and accumulation steps, and `--resume`
continues exactly (step, lambda(t), LR, EMA, data order, optimiser state).
"""

from __future__ import annotations

import contextlib
import fcntl
import hashlib
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import nn

from robot_dift.constants import OBS_FEATURES, OBS_LATENTS
from robot_dift.data import open_dataset_with_state
from robot_dift.data.cache import FrameFeatureCache, model_fingerprint
from robot_dift.data.stats import dataset_stats
from robot_dift.data.windows import WindowConfig, WindowedDataset, collate_windows, resize_frames
from robot_dift.encoders import get_spec
from robot_dift.io_utils import write_json_atomic
from robot_dift.policy.ema import make_ema
from robot_dift.policy.policy import RobotDiftPolicy, preprocess_images
from robot_dift.precision import ResolvedPrecision, resolve_precision
from robot_dift.rng import STREAM_FEATURE_DRAW, KeyedRandom
from robot_dift.train.config import TrainConfig
from robot_dift.train.runner import CONFIG_FILE, StepRunner

SUMMARY_FILE = "train_summary.json"


def global_batch_indices(step: int, num_samples: int, batch_size: int, seed: int) -> np.ndarray:
    """Dataset indices of optimiser step `step`'s global batch: epochs of seeded permutations, read in order."""
    start = step * batch_size
    out = []
    while len(out) < batch_size:
        epoch, offset = divmod(start + len(out), num_samples)
        perm = np.random.default_rng((seed, epoch)).permutation(num_samples)
        out.extend(perm[offset : offset + batch_size - len(out)].tolist())
    return np.asarray(out, dtype=np.int64)


def select_noise_draws(batch: dict, rng: KeyedRandom) -> dict:
    """Cached maps of a stochastic encoder hold K noise draws per image, {map: (B, To, V, K, C, H, W)}:
    read one draw per image, keyed by (seed, step, sample, image), as if that noise had been drawn now."""
    features = batch.get(OBS_FEATURES)
    if features is None or next(iter(features.values())).ndim != 7:
        return batch
    b, to, v, k = next(iter(features.values())).shape[:4]
    pick = rng.expand(to * v).randint(0, k, STREAM_FEATURE_DRAW).cpu().reshape(b, to, v)  # (B, To, V)
    index = pick[..., None, None, None, None]  # (B, To, V, 1, 1, 1, 1)
    chosen = {
        name: m.gather(3, index.expand(-1, -1, -1, 1, *m.shape[4:])).squeeze(3)
        for name, m in features.items()
    }  # {map: (B, To, V, C, H, W)}
    return {**batch, OBS_FEATURES: chosen}


class TrainModule(nn.Module):
    """The policy (+ the encoder's Stage I alignment); forward = the stage's loss on one micro-batch."""

    def __init__(self, policy: RobotDiftPolicy, distiller: nn.Module | None, config: TrainConfig):
        super().__init__()
        self.policy, self.distiller, self.config = policy, distiller, config

    def forward(
        self, batch: dict, step: int, sample_ids: Sequence[int]
    ) -> tuple[torch.Tensor, dict[str, Any]]:
        cfg = self.config
        # the one owner of the device rule: every draw of the step (tau, the noise of z_tau, the
        # policy's noise and diffusion step) is made on the model's device here; no layer below moves it
        rng = KeyedRandom(cfg.run.seed, step, sample_ids, self.policy.device)
        batch = select_noise_draws(batch, rng)
        extra = self.distiller.maps if self.distiller is not None else ()
        loss_policy, features = self.policy.compute_loss(batch, rng=rng, extra_maps=extra)
        logs: dict[str, Any] = {"loss/policy": loss_policy.detach()}
        loss = loss_policy
        if self.distiller is not None:
            per_sample = features.maps[extra[0]].shape[0] // len(sample_ids)  # To V images per sample
            loss_align, align_logs = self.distiller.align(features, rng.expand(per_sample))
            lam = cfg.distill.weight(step, cfg.run.steps)
            loss = loss_policy + lam * loss_align
            logs.update(align_logs)
            logs.update({"loss/align": loss_align.detach(), "lambda": lam})
        logs["loss/total"] = loss.detach()
        return loss, logs


# -- building --------------------------------------------------------------------------------------


def resolve_data_fields(cfg: TrainConfig, readers) -> TrainConfig:
    """Fill what the data decides: cameras (the first dataset's unless given), action and state dims."""
    cameras = tuple(cfg.data.cameras or readers[0].camera_keys)
    action_dims = {r.action_dim for r in readers}
    if len(action_dims) != 1:
        dims = [(p, r.action_dim) for p, r in zip(cfg.data.paths, readers, strict=True)]
        raise ValueError(f"datasets disagree on the action dimension: {dims}")
    state_dim = 0
    if cfg.policy.use_state:
        state_dims = {r.state_dim for r in readers}
        if None in state_dims or 0 in state_dims:
            raise ValueError("policy.use_state is on, but a dataset has no state (proprioception)")
        if len(state_dims) != 1:
            raise ValueError(f"datasets disagree on the state dimension: {sorted(state_dims)}")
        state_dim = state_dims.pop()
    policy = cfg.policy.replace(camera_names=cameras, action_dim=action_dims.pop(), state_dim=state_dim)
    return cfg.replace(policy=policy)


def _normalization(readers, use_state: bool):
    stats = [dataset_stats(r) for r in readers]
    a_min = np.min([s["action"].min for s in stats], axis=0)
    a_max = np.max([s["action"].max for s in stats], axis=0)
    if not use_state:
        return a_min, a_max, None, None
    s_min = np.min([s["state"].min for s in stats], axis=0)
    return a_min, a_max, s_min, np.max([s["state"].max for s in stats], axis=0)


def build_train_module(cfg: TrainConfig, readers) -> tuple[TrainModule, TrainConfig]:
    """The stage's policy (+ the Stage I alignment), normalised on the readers' data.

    Returns (module, the config with the data-decided fields filled in). Randomly initialised parts
    (readout, head, g_phi) depend on the run's seed only.
    """
    cfg = resolve_data_fields(cfg, readers)
    torch.manual_seed(cfg.run.seed)
    policy = RobotDiftPolicy(cfg.policy)
    policy.set_normalization(*_normalization(readers, cfg.policy.use_state))
    distiller = None
    if cfg.stage == "stage1" and cfg.distill.enabled:
        distiller = policy.encoder.make_distiller(cfg.distill)
        if distiller is None:
            raise ValueError(f"encoder {cfg.policy.encoder.name!r} has no Teacher to align to")
    return TrainModule(policy, distiller, cfg), cfg


def cache_mode(cfg: TrainConfig, policy: RobotDiftPolicy) -> str:
    """What is cached per frame: "maps" (a frozen encoder's maps; for a stochastic one, those of
    `data.noise_draws` fixed noise draws, one read per image and step), "inputs" (a frozen costly
    input stage, e.g. VAE latents, under a trained encoder), or "none"."""
    if not cfg.data.feature_cache:
        return "none"
    if policy.encoder.maps_cacheable:
        return "maps"
    return "inputs" if policy.encoder.inputs_cacheable else "none"


def build_datasets(cfg: TrainConfig, policy: RobotDiftPolicy, readers, accelerator, progress: bool):
    """Windowed datasets over every reader, with the frozen parts cached per frame (main process
    builds, the others wait). Returns (dataset, what was cached)."""
    mode = cache_mode(cfg, policy)
    size, cameras = policy.image_size, policy.camera_names
    wcfg = WindowConfig(
        n_obs_steps=policy.n_obs_steps,
        horizon=policy.horizon,
        n_action_steps=policy.n_action_steps,
        cameras=cameras,
        image_size=None if mode != "none" else size,
        use_state=policy.use_state,
        in_memory=True,
    )
    cache_root = Path(cfg.data.cache_dir or Path(cfg.run.out) / "cache")
    encoder = policy.encoder
    datasets = []
    for reader in readers:
        cache, key = None, OBS_LATENTS
        if mode == "inputs":
            cache = FrameFeatureCache(
                cache_root,
                reader.fingerprint,
                model_fingerprint(encoder.input_fingerprint_module()),
                {"image_size": size, "input_size": encoder.input_size, "inputs": type(encoder).__name__},
            )
        elif mode == "maps":
            # the encoder's default maps with the read ones: arms that read a subset (single-scale
            # readouts) of one frozen encoder share one cache when they share a cache_dir
            cached = tuple(m for m in encoder.available_maps if m in {*encoder.maps, *policy.read_maps})
            preprocess = {"image_size": size, "maps": list(cached), "text": "instruction"}
            if encoder.stochastic:
                preprocess["noise_draws"] = cfg.data.noise_draws
            cache = FrameFeatureCache(
                cache_root, reader.fingerprint, model_fingerprint(encoder.fingerprint_module()), preprocess
            )
            key = OBS_FEATURES
        if cache is not None:
            if accelerator.is_main_process:
                with _build_lock(cache):  # another job building the same cache: wait, then reuse it
                    _build_cache(cache, mode, reader, policy, progress)
            accelerator.wait_for_everyone()
        datasets.append(
            WindowedDataset(reader, wcfg, feature_cache=cache, progress=progress, feature_key=key)
        )
    return torch.utils.data.ConcatDataset(datasets), mode


@torch.no_grad()
@contextlib.contextmanager
def _build_lock(cache: FrameFeatureCache):
    """An exclusive lock on a cache directory while it is built (jobs sharing a cache_dir run at once)."""
    cache.directory.mkdir(parents=True, exist_ok=True)
    with open(cache.directory / ".build.lock", "w") as f:
        fcntl.flock(f, fcntl.LOCK_EX)
        try:
            yield
        finally:
            fcntl.flock(f, fcntl.LOCK_UN)


def _build_cache(
    cache: FrameFeatureCache, mode: str, reader, policy: RobotDiftPolicy, progress: bool
) -> None:
    size, cameras = policy.image_size, policy.camera_names
    if mode == "inputs":

        def encode(frames: np.ndarray) -> torch.Tensor:  # (n, h, w, 3) uint8 as read
            return policy.encode_inputs(resize_frames(frames, (size, size))).cpu()

        cache.build(reader, encode, cameras, batch_size=64, progress=progress)
        return
    maps = tuple(cache.preprocess["maps"])
    encoder = policy.encoder
    draws = cache.preprocess.get("noise_draws")  # a stochastic encoder: K fixed draws per frame
    for episode in range(reader.num_episodes):  # maps conditioned on each episode's own instruction
        caption = reader.instruction(episode)
        for cam in cameras:  # one noise stream per (episode, camera), read in frame order: resumable
            g = torch.Generator().manual_seed(
                int(hashlib.blake2b(f"{episode}/{cam}".encode(), digest_size=7).hexdigest(), 16)
            )

            def encode(frames: np.ndarray, caption: str = caption, g=g) -> dict[str, torch.Tensor]:
                x = preprocess_images(resize_frames(frames, (size, size)), encoder.input_size).to(
                    policy.device
                )
                inputs = encoder.encode_inputs(x)
                texts = [caption] * len(x)
                if not draws:
                    return {k: v.cpu() for k, v in encoder.forward_inputs(inputs, texts, maps).maps.items()}
                shape = encoder.noise_shape(inputs)
                outs = [
                    encoder.forward_inputs(
                        inputs, texts, maps, torch.randn(shape, generator=g).to(inputs)
                    ).maps
                    for _ in range(draws)
                ]
                return {k: torch.stack([o[k] for o in outs], dim=1).cpu() for k in maps}  # (n, K, C, H, W)

            cache.build(
                reader, encode, [cam], batch_size=64, progress=progress and episode == 0, episodes=[episode]
            )


PRECISION_FILE = "precision.json"


def train_precision(cfg: TrainConfig) -> ResolvedPrecision:
    """The run's autocast precision: `optim.mixed_precision` resolved on the device accelerate will use."""
    device = "cuda" if torch.cuda.is_available() else "cpu"
    return resolve_precision(
        cfg.optim.mixed_precision, device, prefer=cfg.optim.preferred_precision, what="optim.mixed_precision"
    )


def make_accelerator(cfg: TrainConfig):
    from accelerate import Accelerator, DistributedDataParallelKwargs  # lazy: heavy dependency (accelerate)

    return Accelerator(
        cpu=not torch.cuda.is_available(),  # lets a CPU-only `accelerate launch` form a gloo group
        mixed_precision=train_precision(cfg).accelerate,
        log_with=None if cfg.run.tracker == "none" else cfg.run.tracker,
        project_dir=str(cfg.run.out),
        kwargs_handlers=[DistributedDataParallelKwargs(find_unused_parameters=True)],
    )


class TrainJob:
    """A stage ready to run: the prepared module, optimiser, data and the runner around them."""

    def __init__(self, cfg: TrainConfig, accelerator=None, progress: bool = True):
        t_start = time.perf_counter()
        if cfg.run.num_threads:
            torch.set_num_threads(cfg.run.num_threads)
        self.accelerator = acc = accelerator or make_accelerator(cfg)
        world = acc.num_processes
        self.micro = cfg.optim.batch_size // (world * cfg.optim.grad_accum)
        if self.micro * world * cfg.optim.grad_accum != cfg.optim.batch_size:
            raise ValueError(
                f"batch_size={cfg.optim.batch_size} must be divisible by processes x grad_accum = "
                f"{world} x {cfg.optim.grad_accum}"
            )
        state_obs = get_spec(cfg.policy.encoder.name).state_obs  # e.g. oracle-state's object poses
        readers = [open_dataset_with_state(p, state_obs) for p in cfg.data.paths]
        module, self.cfg = build_train_module(cfg, readers)
        module = module.to(acc.device)
        t_data = time.perf_counter()
        self.dataset, self.cached = build_datasets(
            self.cfg, module.policy, readers, acc, progress and acc.is_main_process
        )
        self.data_prep_s = time.perf_counter() - t_data
        params = [p for p in module.parameters() if p.requires_grad]
        optim = self.cfg.optim
        optimizer = torch.optim.Adam(params, lr=optim.lr, weight_decay=optim.weight_decay)
        schedule = torch.optim.lr_scheduler.LinearLR(
            optimizer, 1.0, optim.lr_end_factor, total_iters=cfg.run.steps
        )
        self.ema = make_ema(params, power=optim.ema_power)
        self.module, optimizer = acc.prepare(module, optimizer)
        self.runner = StepRunner(
            self.cfg.run,
            acc,
            self.module,
            optimizer,
            schedule,
            self.ema,
            grad_accum=optim.grad_accum,
            grad_clip=optim.grad_clip,
            name=self.cfg.stage,
            config=self.cfg,
            progress=progress,
            t_job=t_start,
        )

    def step_fn(self, step: int, micro: int) -> tuple[torch.Tensor, dict[str, Any]]:
        """The loss of micro-batch `micro` of step `step` on this process (the runner calls it)."""
        acc, cfg = self.accelerator, self.cfg
        indices = global_batch_indices(step, len(self.dataset), cfg.optim.batch_size, cfg.run.seed)
        lo = (micro * acc.num_processes + acc.process_index) * self.micro
        chunk = range(lo, lo + self.micro)  # positions within the global batch: the randomness keys
        batch = collate_windows([self.dataset[int(indices[i])] for i in chunk])
        return self.module(batch, step, list(chunk))

    def run(self, resume: bool = False) -> dict[str, Any]:
        acc, cfg = self.accelerator, self.cfg
        if acc.is_main_process:
            Path(cfg.run.out).mkdir(parents=True, exist_ok=True)
            write_json_atomic(Path(cfg.run.out) / CONFIG_FILE, cfg.to_dict())
            # what `optim.mixed_precision` resolved to on this machine, and why (beside the config)
            precision = train_precision(cfg)
            write_json_atomic(Path(cfg.run.out) / PRECISION_FILE, precision.as_dict())
            acc.print(
                f"{cfg.stage}: mixed precision {precision.requested} -> {precision.accelerate} ({precision.reason})"
            )
        if cfg.run.tracker != "none":
            acc.init_trackers(f"robot_dift_{cfg.stage}", config=_flat(cfg.to_dict()))
        result = self.runner.run(self.step_fn, resume=resume)
        totals = result["totals"]
        summary = {
            "stage": cfg.stage,
            "encoder": cfg.policy.encoder.name,
            "steps": result["steps"],
            "steps_run": result["steps_run"],
            "skipped_steps": totals["skipped_steps"],
            "stopped_early": result["stopped_early"],
            "feature_cache": self.cached,
            "data_prep_s": self.data_prep_s,
            "train_s": result["loop_s"],
            "samples_per_s": result["steps_run"] * cfg.optim.batch_size / max(result["loop_s"], 1e-9),
            "total_steps_run": totals["steps_run"],  # across resumes
            "total_train_s": totals["train_s"],
            "total_samples_per_s": totals["steps_run"] * cfg.optim.batch_size / max(totals["train_s"], 1e-9),
            "num_processes": acc.num_processes,
            "precision": train_precision(cfg).as_dict(),
        }
        acc.wait_for_everyone()
        if acc.is_main_process:
            summary.update(
                export(acc.unwrap_model(self.module), self.ema, self.runner.params, cfg, Path(cfg.run.out))
            )
            write_json_atomic(Path(cfg.run.out) / SUMMARY_FILE, summary)
        if cfg.run.tracker != "none":
            acc.end_training()
        return summary


def _flat(d: dict, prefix: str = "") -> dict[str, Any]:
    out = {}
    for k, v in d.items():
        key = f"{prefix}{k}"
        if isinstance(v, dict):
            out.update(_flat(v, key + "/"))
        else:
            out[key] = v if isinstance(v, (int, float, str, bool)) else str(v)
    return out


def train(cfg: TrainConfig, resume: bool = False, progress: bool = True, accelerator=None) -> dict[str, Any]:
    """Run (or resume) a stage; returns its summary (also written to <out>/train_summary.json)."""
    return TrainJob(cfg, accelerator, progress).run(resume)


def export(module: TrainModule, ema, trainable, cfg: TrainConfig, out: Path) -> dict[str, str]:
    """Stage I: the deployable backbone (raw and EMA: encoder + S2-FPN, no Teacher or heads) and the
    EMA policy; Stage II: the EMA policy (and the raw one)."""
    policy = module.policy.eval()
    paths = {}
    if cfg.stage == "stage1":
        paths["backbone"] = str(policy.save_encoder_export(out / "backbone"))
    else:
        paths["policy_raw"] = str(policy.save_pretrained(out / "policy_raw"))
    ema.store(trainable)
    ema.copy_to(trainable)
    try:
        if cfg.stage == "stage1":
            paths["backbone_ema"] = str(policy.save_encoder_export(out / "backbone_ema"))
        paths["policy"] = str(policy.save_pretrained(out / "policy"))
    finally:
        ema.restore(trainable)
    return paths
