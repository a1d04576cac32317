"""The VLA: OpenVLA's architecture (Prismatic, `prismatic/extern/hf/modeling_prismatic.py`) with any
vision tower, as a `VisuomotorPolicy`.

    image (1 camera) -> tower -> patch tokens (B, T, C)        OpenVLA: 256 x 2176; DIFT-VLA: 256 x 256
                     -> projector fused-gelu-mlp               Linear(C, 4C) GELU Linear(4C, D) GELU Linear(D, D)
    text  "In: What action should the robot take to {instruction}?\nOut: "   (instruction lower-cased)
    LLM input  [<s>, patch embeddings (T), prompt tokens, action tokens (Da), </s>]
    loss       next-token cross-entropy on the Da action tokens and </s> only (everything else -100)
    decoding   greedy, Da tokens -> bin centres -> un-normalised with q01/q99 (gripper dims masked)

One action per forward pass, as OpenVLA runs: the policy has To = H = Ta = 1, so closed-loop
evaluation and the server re-plan every control step, and 8 executed actions cost 8 passes.
Paper symbols -> code: Da = action_dim, T = tower tokens, D = the LLM's hidden size (4096).
"""

from __future__ import annotations

import json
import os
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import torch
from safetensors.torch import load_file, save_file
from torch import nn

from robot_dift.constants import ACTION, OBS_IMAGES, TASK
from robot_dift.io_utils import atomic_dir, write_json_atomic
from robot_dift.vla.config import VLAConfig
from robot_dift.vla.tokenizer import PAD, ActionNormalizer, ActionTokenizer, build_tiny_tokenizer
from robot_dift.vla.tower import build_tower

IGNORE_INDEX = -100
PROMPT = "In: What action should the robot take to {instruction}?\nOut: "
VLA_CONFIG = "vla_config.json"  # marks a saved VLA folder (robot_dift.policy.load_policy)
NORM_STATS = "norm_stats.json"  # OpenVLA's layout: {dataset: {"action": {"q01", "q99", "mask"}}}
PROJECTOR_WEIGHTS = "projector.safetensors"
LLM_DIR, TOKENIZER_DIR, TOWER_DIR = "language_model", "tokenizer", "tower"
NORM_KEY = "robot_dift"
FORMAT = 1


def prompt_text(instruction: str) -> str:
    """OpenVLA's prompt (PurePromptBuilder, lower-cased instruction as its RLDS transform feeds it)."""
    return PROMPT.format(instruction=instruction.strip().lower().rstrip("."))


class FusedGELUMLP(nn.Module):
    """Prismatic's `fused-gelu-mlp` projector (parameter names as OpenVLA's `projector.*`)."""

    def __init__(self, vision_dim: int, llm_dim: int):
        super().__init__()
        self.fc1 = nn.Linear(vision_dim, 4 * vision_dim)
        self.fc2 = nn.Linear(4 * vision_dim, llm_dim)
        self.fc3 = nn.Linear(llm_dim, llm_dim)
        self.act_fn1, self.act_fn2 = nn.GELU(), nn.GELU()

    def forward(self, x: torch.Tensor) -> torch.Tensor:  # (B, T, C) -> (B, T, D)
        return self.fc3(self.act_fn2(self.fc2(self.act_fn1(self.fc1(x)))))


def build_language_model(config: VLAConfig, tokenizer=None):
    """(LlamaForCausalLM, tokenizer or None, base vocab size): `<PAD>` added and the embeddings
    resized to a multiple of `pad_to_multiple_of`, as Prismatic's LLaMa2LLMBackbone does."""
    # lazy: heavy dependency (transformers)
    from transformers import AutoTokenizer, LlamaConfig, LlamaForCausalLM

    llm_cfg = config.llm
    if tokenizer is None and llm_cfg.tokenizer == "tiny-bytes":
        tokenizer = build_tiny_tokenizer(config.n_bins)
    elif tokenizer is None and (llm_cfg.tokenizer or llm_cfg.source):
        from robot_dift.hub import resolve_source  # lazy: heavy dependency (huggingface_hub)

        tokenizer = AutoTokenizer.from_pretrained(
            str(resolve_source(llm_cfg.tokenizer or llm_cfg.source, "tokenizer"))
        )
    if llm_cfg.source is not None:
        from robot_dift.hub import resolve_source  # lazy: heavy dependency (huggingface_hub)

        path = resolve_source(llm_cfg.source, "language model weights")
        model = LlamaForCausalLM.from_pretrained(str(path), attn_implementation="sdpa")
    else:
        arch = dict(llm_cfg.arch)
        if tokenizer is not None:
            arch["vocab_size"] = int(tokenizer.vocab_size)
        model = LlamaForCausalLM._from_config(LlamaConfig(**arch), attn_implementation="sdpa")
    if tokenizer is not None:
        base_vocab = int(tokenizer.vocab_size)
        if tokenizer.pad_token is None:
            tokenizer.add_special_tokens({"pad_token": PAD})
        n_tokens = len(tokenizer)
    else:  # no tokenizer (latency benchmarks): the vocabulary it would have, <PAD> included
        base_vocab = int(model.config.vocab_size)
        n_tokens = base_vocab + 1
    multiple = llm_cfg.pad_to_multiple_of
    rows = model.get_input_embeddings().weight.shape[0]
    if rows < n_tokens or rows % multiple:
        model.resize_token_embeddings(n_tokens, pad_to_multiple_of=multiple, mean_resizing=False)
    if tokenizer is not None:
        model.config.pad_token_id = tokenizer.pad_token_id
    return model, tokenizer, base_vocab


@torch.no_grad()
def greedy_decode(language_model, inputs: dict[str, torch.Tensor], n_tokens: int) -> torch.Tensor:
    """Greedy decoding of `n_tokens` ids after (left-padded) `inputs` (inputs_embeds, attention_mask,
    position_ids), with the KV cache: one prefill, then one token per step -> (B, n_tokens) ids."""
    mask, pos = inputs["attention_mask"], inputs["position_ids"]
    out = language_model(**inputs, use_cache=True, logits_to_keep=1)
    chosen = []
    for step in range(n_tokens):
        nxt = out.logits[:, -1].argmax(-1)  # (B,)
        chosen.append(nxt)
        if step == n_tokens - 1:
            break
        mask = torch.cat([mask, mask.new_ones(mask.shape[0], 1)], dim=1)
        pos = pos[:, -1:] + 1
        out = language_model(
            input_ids=nxt[:, None], attention_mask=mask, position_ids=pos, cache=out.cache, use_cache=True
        )
    return torch.stack(chosen, dim=1)  # (B, n_tokens)


class VLAPolicy(nn.Module):
    """Implements `robot_dift.policy.interface.VisuomotorPolicy`: one camera, To = H = Ta = 1."""

    n_obs_steps = horizon = n_action_steps = 1
    use_state = False

    def __init__(self, config: VLAConfig, normalizer: ActionNormalizer | None = None, tokenizer=None):
        super().__init__()
        self.config = config
        self.tower = build_tower(config.tower)
        if not config.train_tower:
            self.tower.requires_grad_(False)
        self.language_model, self.tokenizer, base_vocab = build_language_model(config, tokenizer)
        self.projector = FusedGELUMLP(self.tower.width, int(self.language_model.config.hidden_size))
        self.action_tokenizer = ActionTokenizer(base_vocab, config.n_bins)
        if normalizer is not None and normalizer.dim != config.action_dim:
            raise ValueError(
                f"action statistics have {normalizer.dim} dimensions; the VLA predicts action_dim={config.action_dim}"
            )
        self.normalizer = normalizer
        self.lora = False
        self.inference_dtype = "fp32"

    # -- protocol attributes ------------------------------------------------------------------------
    action_dim = property(lambda self: self.config.action_dim)
    camera_names = property(lambda self: (self.config.camera,))
    image_size = property(lambda self: self.config.image_size)

    @property
    def name(self) -> str:
        if self.config.tower.kind == "dinosiglip":
            return "VLA [DINOv2+SigLIP]"
        return "VLA [" + "+".join(p.encoder.name for p in self.config.tower.parts) + "]"

    @property
    def device(self) -> torch.device:
        return self.projector.fc1.weight.device

    def reset(self) -> None:
        """No per-episode state: OpenVLA reads the current frame only."""

    # -- training set-up ---------------------------------------------------------------------------
    def configure_training(self) -> None:
        """What trains, by `config.mode`: projector (+ LoRA adapters on every linear layer of the
        LLM: "lora"; + the whole LLM: "full"; + the tower with `train_tower`)."""
        mode = self.config.mode
        self.language_model.requires_grad_(mode == "full")
        self.projector.requires_grad_(True)
        self.tower.requires_grad_(self.config.train_tower)
        if mode == "lora" and not self.lora:
            try:
                from peft import LoraConfig, get_peft_model  # lazy: optional dependency (the vla extra)
            except ImportError as err:
                raise ImportError(
                    "mode='lora' needs peft: pip install -e '.[vla]' (or pip install peft); "
                    "or train with mode='projector' / 'full'"
                ) from err
            r = self.config.lora_rank
            lora = LoraConfig(
                r=r,
                lora_alpha=min(r, 16),
                lora_dropout=self.config.lora_dropout,
                target_modules="all-linear",
                init_lora_weights="gaussian",
            )
            self.language_model = get_peft_model(self.language_model, lora)
            self.lora = True

    def merged_language_model(self):
        """The LLM with LoRA adapters merged into its weights (a plain LlamaForCausalLM)."""
        if not self.lora:
            return self.language_model
        import copy

        return copy.deepcopy(self.language_model).merge_and_unload()

    # -- sequences ---------------------------------------------------------------------------------
    def _tokenizer(self):
        if self.tokenizer is None:
            raise ValueError(
                "this VLA has no text tokenizer (built without llm.tokenizer / llm.source); give one"
            )
        return self.tokenizer

    def prompt_ids(self, tasks: Sequence[str]) -> list[list[int]]:
        """Token ids of each row's prompt, BOS first (the tokenizer's own special-token handling)."""
        tok = self._tokenizer()
        rows = tok([prompt_text(t) for t in tasks], add_special_tokens=True)["input_ids"]
        for row in rows:
            if not row or row[0] != tok.bos_token_id:
                raise ValueError(
                    f"the tokenizer does not start prompts with BOS ({tok.bos_token!r}): {row[:4]}"
                )
        too_long = [len(r) for r in rows if len(r) + self.action_dim + 1 > self.config.max_text_tokens]
        if too_long:
            raise ValueError(
                f"prompt of {too_long[0]} tokens (+ {self.action_dim} actions + </s>) exceeds "
                f"max_text_tokens={self.config.max_text_tokens}"
            )
        return rows

    def assemble(
        self,
        patches: torch.Tensor,
        ids: Sequence[Sequence[int]],
        labels: Sequence[Sequence[int]] | None = None,
        left_pad: bool = False,
    ) -> dict[str, torch.Tensor]:
        """Per row [BOS, patch embeddings (T), the rest of `ids`], padded to one length.

        patches (B, T, D); ids: B lists starting with BOS; labels: B lists like ids (IGNORE_INDEX
        where no loss) -> {"inputs_embeds" (B, L, D), "attention_mask" (B, L), "position_ids"
        (B, L), "labels" (B, L) with IGNORE_INDEX on BOS, patches and padding}. Right padding for
        training, left padding for batched decoding."""
        embed = self.language_model.get_input_embeddings()
        b, t, d = patches.shape
        lengths = [1 + t + len(r) - 1 for r in ids]
        width = max(lengths)
        device = patches.device
        embeds = patches.new_zeros(b, width, d)
        mask = torch.zeros(b, width, dtype=torch.long, device=device)
        out_labels = torch.full((b, width), IGNORE_INDEX, dtype=torch.long, device=device)
        for i, row in enumerate(ids):
            e = embed(torch.tensor(list(row), device=device)).to(patches.dtype)  # (n, D)
            seq = torch.cat([e[:1], patches[i], e[1:]])  # (1 + T + n - 1, D)
            start = width - len(seq) if left_pad else 0
            embeds[i, start : start + len(seq)] = seq
            mask[i, start : start + len(seq)] = 1
            if labels is not None:
                lab = torch.tensor(list(labels[i]), device=device)
                full = torch.cat([lab[:1], torch.full((t,), IGNORE_INDEX, device=device), lab[1:]])
                out_labels[i, start : start + len(seq)] = full
        position_ids = (mask.cumsum(-1) - 1).clamp(min=0)
        result = {"inputs_embeds": embeds, "attention_mask": mask, "position_ids": position_ids}
        if labels is not None:
            result["labels"] = out_labels
        return result

    def training_rows(self, tasks: Sequence[str], action_ids: torch.Tensor) -> tuple[list, list]:
        """ids = prompt + action tokens + </s>; labels = IGNORE_INDEX on the prompt, then the same."""
        eos = self._tokenizer().eos_token_id
        ids, labels = [], []
        for prompt, acts in zip(self.prompt_ids(tasks), action_ids.tolist(), strict=True):
            target = [*acts, eos]
            ids.append([*prompt, *target])
            labels.append([IGNORE_INDEX] * len(prompt) + target)
        return ids, labels

    # -- observations ------------------------------------------------------------------------------
    def _images(self, obs: Mapping[str, Any]) -> torch.Tensor:
        if OBS_IMAGES not in obs:
            raise KeyError(f"observation batch lacks {OBS_IMAGES!r}; keys: {sorted(obs)}")
        x = obs[OBS_IMAGES]
        if x.ndim != 6 or x.shape[1] != 1 or x.shape[2] != 1:
            raise ValueError(
                f"{OBS_IMAGES} must be (B, To=1, V=1, 3, h, w) for the VLA (one frame of {self.config.camera!r}); "
                f"got {tuple(x.shape)}"
            )
        if x.dtype != torch.uint8:
            raise ValueError(f"{OBS_IMAGES} must be uint8 (0..255); got {x.dtype}")
        return x[:, 0, 0].to(self.device).float().div_(255.0)  # (B, 3, h, w) in [0, 1]

    def _tasks(self, obs: Mapping[str, Any], b: int) -> list[str]:
        tasks = obs.get(TASK)
        if tasks is None or isinstance(tasks, str) or len(tasks) != b:
            raise ValueError(f"{TASK!r} must be a list of {b} instruction strings; got {tasks!r}")
        return list(tasks)

    def patch_embeddings(self, images01: torch.Tensor, tasks: Sequence[str], generator=None) -> torch.Tensor:
        """(B, 3, h, w) in [0, 1] -> projected patch embeddings (B, T, D)."""
        if self.config.train_tower and self.training:
            tokens = self.tower(images01, tasks, generator)
        else:
            with torch.no_grad():
                tokens = self.tower(images01, tasks, generator)
        return self.projector(tokens.to(self.projector.fc1.weight.dtype))

    # -- training ----------------------------------------------------------------------------------
    def compute_loss(self, batch: Mapping[str, Any]) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
        """Cross-entropy on the action tokens and </s>; logs OpenVLA's action accuracy and L1."""
        if self.normalizer is None:
            raise ValueError("the VLA has no action statistics: set them from the training data first")
        images = self._images(batch)
        tasks = self._tasks(batch, images.shape[0])
        actions = batch[ACTION].to(self.device).float()  # (B, 1, Da)
        if actions.ndim != 3 or actions.shape[1:] != (1, self.action_dim):
            raise ValueError(f"{ACTION} must be (B, 1, Da={self.action_dim}); got {tuple(actions.shape)}")
        target = self.action_tokenizer.encode(self.normalizer.normalize(actions[:, 0]).cpu()).to(self.device)
        ids, labels = self.training_rows(tasks, target)
        inputs = self.assemble(self.patch_embeddings(images, tasks), ids, labels)
        out = self.language_model(**inputs)
        logits, lab = out.logits[:, :-1], inputs["labels"][:, 1:]  # next-token targets
        is_action = self.action_tokenizer.is_action(lab) & (lab != IGNORE_INDEX)
        with torch.no_grad():
            pred = logits.argmax(-1)
            acc = (pred[is_action] == lab[is_action]).float().mean()
            l1 = (
                (self.action_tokenizer.decode(pred[is_action]) - self.action_tokenizer.decode(lab[is_action]))
                .abs()
                .mean()
            )
        return out.loss, {"loss/total": out.loss.detach(), "action_accuracy": acc, "action_l1": l1}

    # -- inference ---------------------------------------------------------------------------------
    @torch.no_grad()
    def generate_action_ids(
        self, images01: torch.Tensor, tasks: Sequence[str], generator=None
    ) -> torch.Tensor:
        """Greedy decoding of Da tokens for B rows at once (left-padded, KV cache) -> (B, Da) ids."""
        patches = self.patch_embeddings(images01, tasks, generator)
        inputs = self.assemble(patches, self.prompt_ids(tasks), left_pad=True)
        return greedy_decode(self.language_model, inputs, self.action_dim)

    @torch.no_grad()
    def predict_trajectory(self, obs: Mapping[str, Any], generator=None) -> torch.Tensor:
        """(B, 1, Da) raw actions: one greedy forward pass per row (batched)."""
        if self.normalizer is None:
            raise ValueError("the VLA has no action statistics (norm_stats.json) to un-normalise with")
        images = self._images(obs)
        tasks = self._tasks(obs, images.shape[0])
        gen = generator if isinstance(generator, torch.Generator) else None
        ids = self.generate_action_ids(images, tasks, gen)
        normalized = self.action_tokenizer.decode(ids).to(self.device)  # (B, Da) bin centres
        return self.normalizer.unnormalize(normalized)[:, None]

    def predict_action_chunk(self, obs: Mapping[str, Any], generator=None) -> torch.Tensor:
        return self.predict_trajectory(obs, generator)

    def prepare_for_inference(
        self, dtype: str | None = "fp32", compile: bool = False, cuda_graphs: bool = False, device=None
    ):
        """The deployed path (called by `policy.inference.prepare_for_inference`): eval, no grad,
        the tower, projector and LLM cast once. compile / CUDA graphs are not offered for the VLA."""
        from robot_dift.policy.inference import resolve_dtype  # lazy: the policy stack

        if compile or cuda_graphs:
            raise ValueError("compile / cuda_graphs are not supported for the VLA policy")
        if device is not None:
            self.to(device)
        target = resolve_dtype(dtype or "auto", self.device)  # "auto": fp32 where bf16 is not native
        self.eval().requires_grad_(False)
        self.to(target)
        self.inference_dtype = {torch.float32: "fp32", torch.bfloat16: "bf16", torch.float16: "fp16"}[target]
        return self

    # -- persistence -------------------------------------------------------------------------------
    def set_normalizer(self, normalizer: ActionNormalizer) -> None:
        if normalizer.dim != self.action_dim:
            raise ValueError(
                f"the data's actions have {normalizer.dim} dimensions; this VLA predicts "
                f"action_dim={self.action_dim} (set action_dim to the data's)"
            )
        self.normalizer = normalizer

    def save_pretrained(self, path: str | os.PathLike) -> Path:
        """vla_config.json, norm_stats.json, tokenizer/, language_model/ (LoRA merged),
        projector.safetensors, and the tower (dinosiglip: tower/dino, tower/siglip transformers
        folders; registry: one encoder export per part in tower/part<i>, with its S2-FPN)."""
        path = Path(path)
        with atomic_dir(path) as tmp:
            self.merged_language_model().save_pretrained(tmp / LLM_DIR)
            if self.tokenizer is not None:
                self.tokenizer.save_pretrained(tmp / TOKENIZER_DIR)
            save_file(
                {k: v.detach().contiguous() for k, v in self.projector.state_dict().items()},
                str(tmp / PROJECTOR_WEIGHTS),
            )
            tower_cfg = self.config.tower
            if tower_cfg.kind == "dinosiglip":
                self.tower.dino.save_pretrained(tmp / TOWER_DIR / "dino")
                self.tower.siglip.save_pretrained(tmp / TOWER_DIR / "siglip")
                tower_cfg = tower_cfg.replace(
                    dino_source=f"{TOWER_DIR}/dino",
                    siglip_source=f"{TOWER_DIR}/siglip",
                    dino_arch=None,
                    siglip_arch=None,
                )
            else:
                parts = []
                for i, (part, enc, fpn) in enumerate(
                    zip(tower_cfg.parts, self.tower.encoders, self.tower.fpns, strict=True)
                ):
                    folder = f"{TOWER_DIR}/part{i}"
                    if isinstance(fpn, nn.Identity):
                        enc.save_pretrained(tmp / folder)
                    else:
                        enc.save_pretrained(
                            tmp / folder,
                            extras={"fpn": fpn.config.to_dict(), "readout_kind": "s2fpn"},
                            tensors={"fpn": fpn.state_dict()},
                        )
                    parts.append(part.replace(encoder=part.encoder.replace(source=folder)))
                tower_cfg = tower_cfg.replace(parts=tuple(parts))
            config = self.config.replace(
                tower=tower_cfg,
                llm=self.config.llm.replace(
                    source=LLM_DIR, arch=None, tokenizer=TOKENIZER_DIR if self.tokenizer is not None else None
                ),
            )
            write_json_atomic(tmp / VLA_CONFIG, {"format": FORMAT, "kind": "vla", **config.to_dict()})
            if self.normalizer is not None:
                write_json_atomic(tmp / NORM_STATS, {NORM_KEY: {"action": self.normalizer.to_dict()}})
        return path

    @classmethod
    def from_pretrained(cls, source: str | os.PathLike, **overrides) -> VLAPolicy:
        """A saved VLA folder (or hub id), in eval mode."""
        from robot_dift.hub import resolve_source  # lazy: heavy dependency (huggingface_hub)

        path = resolve_source(source, "VLA policy")
        for name in (VLA_CONFIG, LLM_DIR, PROJECTOR_WEIGHTS):
            if not (path / name).exists():
                raise FileNotFoundError(f"{str(source)!r} is not a saved VLA: missing {name}")
        data = json.loads((path / VLA_CONFIG).read_text())
        data.pop("format", None), data.pop("kind", None)
        data.update(overrides)
        config = VLAConfig.from_dict(data)
        llm = config.llm.replace(
            source=str(path / config.llm.source),
            tokenizer=str(path / config.llm.tokenizer) if config.llm.tokenizer else None,
        )
        tower = config.tower
        if tower.kind == "dinosiglip":
            tower = tower.replace(
                dino_source=str(path / tower.dino_source), siglip_source=str(path / tower.siglip_source)
            )
        else:
            from robot_dift.encoders import export_config  # lazy: the registry pulls diffusers

            parts = tuple(p.replace(encoder=export_config(path / p.encoder.source)) for p in tower.parts)
            tower = tower.replace(parts=parts)
        config = config.replace(llm=llm, tower=tower)
        normalizer = None
        if (path / NORM_STATS).is_file():
            stats = json.loads((path / NORM_STATS).read_text())
            normalizer = ActionNormalizer.from_dict(next(iter(stats.values()))["action"])
        policy = cls(config, normalizer)
        policy.projector.load_state_dict(load_file(str(path / PROJECTOR_WEIGHTS)))
        return policy.eval()


def is_vla_folder(path: str | os.PathLike) -> bool:
    return (Path(path) / VLA_CONFIG).is_file()
