"""The ICWM sequence for Qwen2.5-VL: one chat-template conversation with 2N+1 images.

    system: <system prompt>
    user:   Interaction clips of this setup:
            Clip 1: start <image o_s> action <a tokens> end <image o_e>
            ...                                                  (N clips; none for MV/EXP)
            Current view: <image o_t>
            Task: <instruction>  [Camera azimuth A degrees, elevation E degrees.]  (EXP)
    assistant: <robot_action_k> ... <robot_action_end>

Everything before the query image's ``<|vision_start|>`` depends on the context alone: that
token range is the *prefix* whose key/values ``encode_context`` caches. A special token
starts the query, so the BPE of the prefix never depends on what follows it.
Labels are -100 everywhere except the assistant's action tokens and the end token.
"""

from __future__ import annotations

import dataclasses
from typing import Any

import numpy as np
import torch
import torch.nn.functional as F

from icwm.models.qwen.config import ACTION_END_TOKEN, ACTION_TOKEN, QwenConfig
from icwm.models.qwen.raymap import RAY_TOKEN
from icwm.models.qwen.vocab import ActionVocab
from icwm.types import ABLATIONS

IMAGE_PAD, VISION_START = "<|image_pad|>", "<|vision_start|>"
IMAGE_TEXT = "<|vision_start|><|image_pad|><|vision_end|>"  # the template's image item
CLIPS_MARK = "<<icwm-clips>>"  # where the parallel layout's clip windows go


@dataclasses.dataclass(frozen=True)
class PatchSpec:
    """The image processor's patching (from ``preprocessor_config.json``)."""

    patch_size: int = 14
    merge_size: int = 2
    temporal_patch_size: int = 2
    mean: tuple[float, float, float] = (0.48145466, 0.4578275, 0.40821073)
    std: tuple[float, float, float] = (0.26862954, 0.26130258, 0.27577711)

    @classmethod
    def from_image_processor(cls, proc: Any) -> PatchSpec:
        return cls(
            patch_size=int(proc.patch_size),
            merge_size=int(proc.merge_size),
            temporal_patch_size=int(proc.temporal_patch_size),
            mean=tuple(float(x) for x in proc.image_mean),
            std=tuple(float(x) for x in proc.image_std),
        )

    def tokens_per_image(self, size: int) -> int:
        return (size // self.patch_size) ** 2 // self.merge_size**2


def pixel_values(
    images: torch.Tensor | list[torch.Tensor],
    size: int,
    spec: PatchSpec,
    device: torch.device | None = None,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Qwen2-VL patches of square images, computed in torch on ``device``.

    images: [M, 3, H, W] uint8, or a list of M [3, H, W] uint8 images of any sizes ->
    (pixel_values [M * g * g, 3 * tp * p * p] float32, image_grid_thw [M, 3] long) with
    g = size / patch. Same layout and normalisation as transformers' Qwen2VLImageProcessor
    (checked in the tests) without its PIL round trip. Every image is resized on its own
    (the same op whatever else is in the batch), so a prompt's pixels do not depend on
    how its images are grouped: the cached and the uncached paths see the same values.
    """
    if isinstance(images, torch.Tensor):
        if images.ndim != 4 or images.shape[1] != 3:
            raise ValueError(f"images must be [M, 3, H, W], got {tuple(images.shape)}")
        groups = [images]
    else:
        groups = _same_size_runs(images)
    x = torch.cat([_unit_square(g.to(device or g.device), size) for g in groups])
    mean = torch.tensor(spec.mean, device=x.device).view(1, 3, 1, 1)
    std = torch.tensor(spec.std, device=x.device).view(1, 3, 1, 1)
    x = (x - mean) / std
    m, p, k, tp = len(x), spec.patch_size, spec.merge_size, spec.temporal_patch_size
    g = size // p
    x = x.view(m, 3, g // k, k, p, g // k, k, p).permute(0, 2, 5, 3, 6, 1, 4, 7)
    # [M, g/k, g/k, k, k, C, p, p]: merge groups contiguous, as the patch merger expects.
    x = x.unsqueeze(6).expand(*x.shape[:6], tp, p, p)  # a still image repeated in time
    grid = torch.tensor([[1, g, g]] * m, dtype=torch.long, device=x.device)
    return x.reshape(m * g * g, 3 * tp * p * p), grid


def _same_size_runs(images: list[torch.Tensor]) -> list[torch.Tensor]:
    """[3, H, W] images -> consecutive runs of one size, each stacked [m, 3, H, W]."""
    runs: list[list[torch.Tensor]] = []
    for im in images:
        if im.ndim != 3 or im.shape[0] != 3:
            raise ValueError(f"each image must be [3, H, W], got {tuple(im.shape)}")
        if runs and runs[-1][0].shape == im.shape:
            runs[-1].append(im)
        else:
            runs.append([im])
    return [torch.stack(r) for r in runs]


def _unit_square(images: torch.Tensor, size: int) -> torch.Tensor:
    """[m, 3, H, W] uint8 -> [m, 3, size, size] float in [0, 1] (bicubic, antialiased)."""
    x = images.float() / 255.0
    if x.shape[-2:] != (size, size):
        x = F.interpolate(x, size=(size, size), mode="bicubic", antialias=True, align_corners=False)
        x = x.clamp(0.0, 1.0)
    return x


@dataclasses.dataclass
class EncodedPrompt:
    """One row's token ids and images.

    ids:          [L] token ids, image pads expanded to tokens_per_image each
    images:       [M, 3, H, W] uint8 in order of appearance (the query image last); a list
                  of [3, H, W] where the sizes differ
    prefix_len:   tokens before the query image (the cacheable context prefix)
    target_start: index of the first action token of the answer (None: prompt only)
    target_len:   answer tokens that carry a label (action tokens + end token)
    clip_spans:   parallel clip windows only: each clip's [start, end) token range (the
                  preamble before the first, the query from the last end on); None: causal
    """

    ids: list[int]
    images: torch.Tensor | list[torch.Tensor]
    prefix_len: int
    target_start: int | None = None
    target_len: int = 0
    clip_spans: list[tuple[int, int]] | None = None

    def labels(self) -> list[int]:
        out = [-100] * len(self.ids)
        if self.target_start is not None:
            end = self.target_start + self.target_len
            out[self.target_start : end] = self.ids[self.target_start : end]
        return out


class PromptBuilder:
    """Turns one sample (a batch row) into the conversation's token ids."""

    def __init__(
        self,
        tokenizer: Any,
        vocab: ActionVocab,
        qcfg: QwenConfig,
        variant: str,
        spec: PatchSpec,
        action_tokenizer: Any,
        max_context: int,
    ) -> None:
        self.tokenizer, self.vocab, self.qcfg, self.variant = tokenizer, vocab, qcfg, variant
        self.spec, self.action_tokenizer, self.max_context = spec, action_tokenizer, max_context
        self.image_pad_id = tokenizer.convert_tokens_to_ids(IMAGE_PAD)
        self.vision_start_id = tokenizer.convert_tokens_to_ids(VISION_START)
        self.tokens_per_image = spec.tokens_per_image(qcfg.image_size)

    # --- the conversation ---------------------------------------------------------------

    def _action_text(self, actions: np.ndarray) -> str:
        if self.qcfg.clip_actions == "text":
            return "; ".join(" ".join(f"{v:+.2f}" for v in step) for step in actions)
        try:
            ids = self.action_tokenizer.encode(actions)
        except ValueError as e:
            raise ValueError(
                f"cannot encode a context clip's actions {actions.shape} as action tokens ({e}); "
                "use clips of the tokenizer's chunk length or QwenConfig.clip_actions='text'"
            ) from e
        return "".join(ACTION_TOKEN.format(k) for k in ids)

    def conversation(
        self, sample: dict[str, Any], ablation: str = "none", windows: list | None = None
    ) -> tuple[list[dict[str, Any]], list[torch.Tensor]]:
        """Chat messages (user turn only) and the images they reference, in order.

        ``windows`` (a list, filled here): the parallel layout. Each clip's content items
        go to their own list in ``windows`` (unnumbered: a clip reads the same in any slot)
        and the messages hold CLIPS_MARK where the clips go."""
        if ablation not in ABLATIONS:
            raise ValueError(f"unknown ablation {ablation!r}: valid are {ABLATIONS}")
        content: list[dict[str, Any]] = []
        images: list[torch.Tensor] = []

        def image(img: Any) -> None:
            content.append({"type": "image"})
            images.append(_chw(img))

        clips = self._clip_indices(sample, ablation)
        if clips:
            content.append({"type": "text", "text": "Interaction clips of this setup:\n"})
        blank = ablation == "no_images" and self.qcfg.no_images == "blank"
        outer = content
        if windows is not None and clips:
            outer.append({"type": "text", "text": CLIPS_MARK})
        for n, i in enumerate(clips):
            if windows is not None:
                content = []
                windows.append(content)
            start, end = sample["context_start"][i], sample["context_end"][i]
            label = "Clip" if windows is not None else f"Clip {n + 1}"
            content.append({"type": "text", "text": f"{label}: start "})
            if ablation == "no_images" and not blank:
                content.append({"type": "text", "text": "[no image]"})
            else:
                image(torch.zeros_like(torch.as_tensor(start)) if blank else start)
            if ablation != "no_actions":
                acts = np.asarray(torch.as_tensor(sample["context_actions"][i]).cpu(), np.float64)
                content.append({"type": "text", "text": f" action {self._action_text(acts)}"})
            content.append({"type": "text", "text": " end "})
            if ablation == "no_images" and not blank:
                content.append({"type": "text", "text": "[no image]"})
            else:
                image(torch.zeros_like(torch.as_tensor(end)) if blank else end)
            content.append({"type": "text", "text": "\n"})
        content = outer
        content.append({"type": "text", "text": "Current view: "})
        image(sample["query_obs"])
        if self.variant == "exp_ray":  # its camera: the ray map's token (no camera words)
            content.append({"type": "text", "text": RAY_TOKEN})
        task = f"\nTask: {sample.get('instruction', '')}"
        if self.variant == "exp":
            az, el = (float(v) for v in torch.as_tensor(sample["camera"]).tolist())
            task += f"\nCamera azimuth {az:.1f} degrees, elevation {el:.1f} degrees."
        content.append({"type": "text", "text": task})
        messages = [
            {"role": "system", "content": [{"type": "text", "text": self.qcfg.system_prompt}]},
            {"role": "user", "content": content},
        ]
        return messages, images

    def _clip_indices(self, sample: dict[str, Any], ablation: str) -> list[int]:
        if self.variant != "icwm" or ablation == "no_context" or "context_start" not in sample:
            return []
        n = len(sample["context_start"])
        mask = sample.get("context_mask")
        keep = [i for i in range(n) if mask is None or bool(mask[i])]
        if len(keep) > self.max_context:
            raise ValueError(f"{len(keep)} context clips exceed max_context={self.max_context}")
        return keep

    # --- tokens ---------------------------------------------------------------------------

    def encode(
        self, sample: dict[str, Any], with_target: bool, ablation: str = "none"
    ) -> EncodedPrompt:
        windows: list | None = [] if self.qcfg.clip_windows == "parallel" else None
        messages, images = self.conversation(sample, ablation, windows)
        target: list[int] = []
        if with_target:
            action_ids = [int(t) for t in torch.as_tensor(sample["action_tokens"]) if t >= 0]
            target = self.vocab.to_tokens(action_ids) + [self.vocab.end_id]
            answer = "".join(ACTION_TOKEN.format(k) for k in action_ids) + ACTION_END_TOKEN
            messages = [*messages, {"role": "assistant", "content": answer}]
        text = self.tokenizer.apply_chat_template(
            messages, tokenize=False, add_generation_prompt=not with_target
        )
        spans = None
        if windows:  # preamble, each clip, the query: tokenized apart, so none depends on
            head, tail = text.split(CLIPS_MARK)  # its neighbours (any N, any order)
            parts = [head, *(_render(items) for items in windows), tail]
            pieces = [
                self._expand(self.tokenizer(t, add_special_tokens=False)["input_ids"])
                for t in parts
            ]
            ids, spans = list(pieces[0]), []
            for piece in pieces[1:-1]:
                spans.append((len(ids), len(ids) + len(piece)))
                ids.extend(piece)
            prefix_len = len(ids)  # the query ("Current view: ...") follows the clips
            ids.extend(pieces[-1])
            self._check_images(ids, len(images))
        else:
            raw = self.tokenizer(text, add_special_tokens=False)["input_ids"]
            ids = self._expand_images(raw, len(images))
            starts = [i for i, t in enumerate(ids) if t == self.vision_start_id]
            prefix_len = starts[-1]  # the query image opens the non-context part
        enc = EncodedPrompt(ids, self._stack(images), prefix_len, clip_spans=spans)
        if with_target:
            enc.target_start = _find_last(ids, target)
            enc.target_len = len(target)
        return enc

    def _stack(self, images: list[torch.Tensor]) -> torch.Tensor | list[torch.Tensor]:
        """[M, 3, H, W] uint8 when all images have one size, else the list itself: images
        are resized to the model's size only in ``pixel_values``, each on its own."""
        if all(im.shape == images[0].shape for im in images):
            return torch.stack(images)
        return list(images)

    def _expand_images(self, raw: list[int], n_images: int) -> list[int]:
        if sum(t == self.image_pad_id for t in raw) != n_images:
            raise ValueError(
                f"the chat template rendered {sum(t == self.image_pad_id for t in raw)} image "
                f"placeholders for {n_images} images; it must emit {IMAGE_PAD} per image"
            )
        return self._expand(raw)

    def _expand(self, raw: list[int]) -> list[int]:
        out: list[int] = []
        for t in raw:
            out.extend([t] * self.tokens_per_image if t == self.image_pad_id else [t])
        return out

    def _check_images(self, ids: list[int], n_images: int) -> None:
        if sum(t == self.image_pad_id for t in ids) != n_images * self.tokens_per_image:
            raise ValueError(
                f"the parallel prompt's image placeholders do not match {n_images} images"
            )


def _render(items: list[dict[str, Any]]) -> str:
    """A clip's content items as the Qwen2-VL chat template writes them."""
    return "".join(IMAGE_TEXT if it["type"] == "image" else it["text"] for it in items)


def _chw(img: Any) -> torch.Tensor:
    """An image as a [3, H, W] uint8 tensor (numpy observations come as [H, W, 3])."""
    img = torch.as_tensor(np.asarray(img) if not isinstance(img, torch.Tensor) else img)
    if img.ndim != 3 or 3 not in (img.shape[0], img.shape[-1]):
        raise ValueError(f"expected an RGB image [3, H, W] or [H, W, 3], got {tuple(img.shape)}")
    if img.shape[0] != 3:
        img = img.permute(2, 0, 1)
    if img.dtype != torch.uint8:
        raise ValueError(f"expected a uint8 image, got {img.dtype}")
    return img


def _find_last(ids: list[int], sub: list[int]) -> int:
    for start in range(len(ids) - len(sub), -1, -1):
        if ids[start : start + len(sub)] == sub:
            return start
    raise ValueError("the answer's action tokens are not in the rendered conversation")


def batch_rows(batch: dict[str, Any]) -> list[dict[str, Any]]:
    """Split a collated batch into per-row sample dicts (tensors indexed, lists indexed)."""
    n = len(batch["query_obs"])
    rows = []
    for b in range(n):
        row = {}
        for key, value in batch.items():
            if isinstance(value, torch.Tensor | np.ndarray | list | tuple) and len(value) == n:
                row[key] = value[b]
            else:
                row[key] = value
        rows.append(row)
    return rows
