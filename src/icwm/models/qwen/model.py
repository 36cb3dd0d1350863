"""QwenActionModel: ICWM / MV / EXP on a Qwen2.5-VL backbone (the paper's model).

loss:            NLL of the assistant's action tokens (+ end token), one forward per batch.
encode_context:  runs the context prefix once (use_cache) and keeps its key/values.
generate:        greedy decoding restricted to the action tokens and the end token; with a
                 context cache only the query part (image, instruction) is computed.

Positions. Qwen2.5-VL rotates queries/keys by 3-D M-RoPE positions (temporal, height,
width) from ``get_rope_index``: text advances all three by one per token, an image's tokens
share a start and spread over its grid, and the next text resumes after the grid's largest
index. Every row's positions are computed here and passed explicitly, so the model never
falls back on its stateful ``rope_deltas``. For the cached path, the positions of a suffix
equal the suffix's own ``get_rope_index`` shifted by the prefix's next position (all three
components start from the running offset), which the tests check against the full sequence.
"""

from __future__ import annotations

import collections
import copy
import dataclasses
from typing import Any

import torch
import torch.nn.functional as F

from icwm.models.base import ActionModel, action_token_batch
from icwm.models.qwen.config import QwenConfig
from icwm.models.qwen.raymap import RAY_TOKEN, RayMapToken, splice_ray_tokens
from icwm.models.qwen.sequence import (
    EncodedPrompt,
    PatchSpec,
    PromptBuilder,
    batch_rows,
    pixel_values,
)
from icwm.models.qwen.vocab import ActionVocab
from icwm.models.qwen.windows import ParallelPool, parallel_prefixes, window_inputs


@dataclasses.dataclass
class PrefixCache:
    """The context prefix of one row, computed once.

    ids:           [P] the prefix token ids (system prompt, clips, "Current view: ")
    cache:         the transformers key/value cache after the prefix (copied per use)
    next_position: the M-RoPE position the first query token takes
    ablation:      the model's ablation when the prefix was built (it must match at use)
    """

    ids: list[int]
    cache: Any
    next_position: int
    ablation: str = "none"


CONTEXT_KEYS = ("context_start", "context_actions", "context_end", "context_mask")


class QwenContextCache:
    """What ``encode_context`` returns: the context clips of B rows and, computed on first
    use, one PrefixCache per row for each ablation the model is used with (keyed by it: a
    prefix built without the clip images is not the full context's).

    ``select(index)`` picks clips (e.g. N of a 20-clip probe pool). A causal prefix cannot
    be gathered from a longer one, so a selection computes its own prefix, memoised by the
    index: holding the same clips for an episode reuses one prefix at every step, while
    resampling clips every step recomputes it (as the uncached path would). With parallel
    clip windows (``QwenConfig.clip_windows``) each clip's key/values are computed once
    (``ParallelPool``) and a selection concatenates them: no prefill per selection.
    """

    MEMO_SIZE = 8  # selections kept (each ~28 MB of key/values for 3B, N=5, 224 px)

    def __init__(
        self,
        model: QwenActionModel,
        batch: dict[str, Any],
        pool: ParallelPool | None = None,
        index: torch.Tensor | None = None,
    ) -> None:
        self.model, self.batch, self.index = model, batch, index
        if pool is None and model.qcfg.clip_windows == "parallel" and model.variant == "icwm":
            pool = ParallelPool(model, batch)
        self.pool = pool  # parallel windows: the clips' key/values, shared by selections
        self._prefixes: dict[str, list[PrefixCache]] = {}
        self._memo: collections.OrderedDict[tuple, QwenContextCache] = collections.OrderedDict()

    def __len__(self) -> int:
        first = self.batch.get("context_start", self.batch.get("query_obs"))
        return len(first)

    def prefixes(self) -> list[PrefixCache]:
        """The rows' prefixes under the model's current ablation."""
        key = self.model.ablation
        if key not in self._prefixes:
            found = None
            if self.pool is not None:
                found = parallel_prefixes(self.model, self.pool, self.batch, self.index)
            self._prefixes[key] = found or self.model.encode_prefixes(self.batch)
        return self._prefixes[key]

    def select(self, clip_index: torch.Tensor) -> QwenContextCache:
        """Clips ``clip_index`` [n] (shared by all rows) or [B, n] of this context."""
        index = torch.as_tensor(clip_index, dtype=torch.long).cpu()
        if index.ndim == 1:
            index = index[None].expand(len(self), -1)
        if index.shape[0] != len(self):
            raise ValueError(f"clip_index has {index.shape[0]} rows, the context has {len(self)}")
        key = tuple(map(tuple, index.tolist()))
        if key in self._memo:
            self._memo.move_to_end(key)
            return self._memo[key]
        rows = torch.arange(len(self))[:, None]
        sub = {
            k: torch.as_tensor(v)[rows, index] for k, v in self.batch.items() if k in CONTEXT_KEYS
        }
        if self.pool is not None and self.index is None:
            self._memo[key] = QwenContextCache(self.model, sub, self.pool, index)
        else:  # a selection of a selection: its own clips (a causal prefix of its own)
            self._memo[key] = QwenContextCache(self.model, sub)
        while len(self._memo) > self.MEMO_SIZE:
            self._memo.popitem(last=False)
        return self._memo[key]


class QwenActionModel(ActionModel):
    # The paper's ablations: clip images or actions left out of the prompt (``set_ablation``).
    omitted_ablations = ("no_actions", "no_images", "no_context")

    def __init__(
        self,
        backbone: Any,
        tokenizer: Any,
        vocab: ActionVocab,
        spec: PatchSpec,
        action_tokenizer: Any,
        variant: str,
        qcfg: QwenConfig,
        max_context: int,
        max_action_tokens: int,
        cfg: Any = None,
    ) -> None:
        super().__init__()
        self.cfg = cfg  # the ModelConfig (ModelPolicy reads obs_mode, clip_steps, ...)
        self.backbone = backbone  # Qwen2_5_VLForConditionalGeneration
        self.tokenizer, self.vocab, self.spec, self.qcfg = tokenizer, vocab, spec, qcfg
        self.variant = variant
        self.max_action_tokens = max_action_tokens
        self.ablation = "none"  # context ablation applied when building prompts
        self.builder = PromptBuilder(
            tokenizer, vocab, qcfg, variant, spec, action_tokenizer, max_context
        )
        self.action_tokenizer = action_tokenizer
        self.pad_id = tokenizer.pad_token_id if tokenizer.pad_token_id is not None else 0
        # EXP-ray: the query camera's ray map as one token after the query image.
        self.ray: RayMapToken | None = None
        self.ray_token_id = -1
        if variant == "exp_ray":
            width = backbone.get_input_embeddings().weight.shape[1]
            self.ray = RayMapToken(width).to(self.device)
            self.ray_token_id = int(tokenizer.convert_tokens_to_ids(RAY_TOKEN))

    def set_ablation(self, name: str) -> None:
        """Leave the clips' images / actions / the clips out of every later prompt."""
        valid = ("none", *self.omitted_ablations)
        if name not in valid:
            raise ValueError(f"unknown ablation {name!r}: valid are {valid}")
        self.ablation = name

    def encode_pool(self, batch: dict[str, Any]) -> QwenContextCache:
        """The probe pool; each selection's prefix is computed on first use (see
        QwenContextCache.select). Parallel clip windows: every clip's key/values now."""
        context = self.encode_context(batch)
        if context.pool is not None:
            context.pool.compute_all()
        return context

    @property
    def device(self) -> torch.device:
        return self.backbone.get_input_embeddings().weight.device

    # --- shared pieces --------------------------------------------------------------------

    def _vision(
        self, images: torch.Tensor | list[torch.Tensor]
    ) -> tuple[torch.Tensor | None, torch.Tensor | None]:
        """[M, 3, H, W] uint8 (or M [3, H, W] of any sizes) -> (pixel_values,
        image_grid_thw) on the model's device."""
        if len(images) == 0:
            return None, None
        return pixel_values(images, self.qcfg.image_size, self.spec, self.device)

    def _positions(
        self, ids: torch.Tensor, grid: torch.Tensor | None, attention_mask: torch.Tensor | None
    ) -> torch.Tensor:
        """[B, L] ids -> [3, B, L] M-RoPE positions (0-based per row)."""
        mm_types = (ids == self.backbone.config.image_token_id).int()
        positions, _ = self.backbone.model.get_rope_index(
            ids, mm_token_type_ids=mm_types, image_grid_thw=grid, attention_mask=attention_mask
        )
        return positions

    def _ray_embeds(self, input_ids: torch.Tensor, ray_map: Any) -> torch.Tensor | None:
        """exp_ray: the token embeddings of ``input_ids`` [B, L] with each row's ray map
        (``ray_map`` [B, 6, H, W], one per placeholder, row-major) added at its placeholder;
        None for the other variants (the backbone then embeds the ids itself)."""
        if self.ray is None or not bool((input_ids == self.ray_token_id).any()):
            return None
        if ray_map is None:
            raise ValueError(
                "an exp_ray model needs batch['ray_map'] [B, 6, H, W]: the Plücker ray map "
                "of each query's camera (icwm.envs.raymap)"
            )
        embeds = self.backbone.get_input_embeddings()(input_ids)
        rays = self.ray(torch.as_tensor(ray_map).to(self.device))
        return splice_ray_tokens(embeds, input_ids, self.ray_token_id, rays)

    # --- training -------------------------------------------------------------------------

    def collate(self, encoded: list[EncodedPrompt]) -> dict[str, torch.Tensor]:
        """Right-padded input_ids / attention_mask / labels [B, L] and the batch's images."""
        length = max(len(e.ids) for e in encoded)
        ids = torch.full((len(encoded), length), self.pad_id, dtype=torch.long)
        mask = torch.zeros((len(encoded), length), dtype=torch.long)
        labels = torch.full((len(encoded), length), -100, dtype=torch.long)
        for b, e in enumerate(encoded):
            ids[b, : len(e.ids)] = torch.tensor(e.ids)
            mask[b, : len(e.ids)] = 1
            labels[b, : len(e.ids)] = torch.tensor(e.labels())
        images = [im for e in encoded for im in e.images]  # row-major, as the placeholders
        return {"input_ids": ids, "attention_mask": mask, "labels": labels, "images": images}

    def loss(self, batch: dict[str, Any]) -> torch.Tensor:
        if "action_tokens" not in batch:
            batch = {
                **batch,
                "action_tokens": action_token_batch(self.action_tokenizer, batch["actions"]),
            }
        encoded = [self.builder.encode(r, True, self.ablation) for r in batch_rows(batch)]
        inputs = self.collate(encoded)
        inputs = {k: v if k == "images" else v.to(self.device) for k, v in inputs.items()}
        pixels, grid = self._vision(inputs["images"])
        mask: Any = inputs["attention_mask"]
        if any(e.clip_spans for e in encoded):  # parallel clip windows
            positions, mask = window_inputs(self, encoded, inputs["input_ids"], grid)
        else:
            positions = self._positions(inputs["input_ids"], grid, mask)
        hidden = self.backbone.model(
            input_ids=inputs["input_ids"],
            inputs_embeds=self._ray_embeds(inputs["input_ids"], batch.get("ray_map")),
            attention_mask=mask,
            position_ids=positions,
            pixel_values=pixels,
            image_grid_thw=grid,
            use_cache=False,
        ).last_hidden_state  # [B, L, H]
        # Logits only where a label follows: the 150k-wide head over every context token
        # would cost more memory than the backbone itself.
        targets = inputs["labels"][:, 1:]
        selected = targets != -100
        logits = self.backbone.lm_head(hidden[:, :-1][selected])  # [n_targets, vocab]
        return F.cross_entropy(logits.float(), targets[selected])

    # --- inference ------------------------------------------------------------------------

    def _prefill(
        self,
        ids: list[int],
        images: torch.Tensor,
        offset: int,
        cache: Any | None,
        ray_map: torch.Tensor | None = None,
        windows: EncodedPrompt | None = None,
    ) -> tuple[torch.Tensor, Any, int]:
        """Run ``ids`` (one row) after ``cache``; returns (last logits [V], cache, next pos).
        ``ray_map`` [1, 6, H, W]: the row's query camera (exp_ray). ``windows``: the whole
        row's EncodedPrompt with parallel clip windows (its positions and mask are used)."""
        input_ids = torch.tensor([ids], dtype=torch.long, device=self.device)
        pixels, grid = self._vision(images)
        mask = None
        if windows is not None and windows.clip_spans:
            if offset or cache is not None:
                raise ValueError("a windowed prompt is prefilled whole (offset 0, no cache)")
            positions, mask = window_inputs(self, [windows], input_ids, grid)
        else:
            positions = self._positions(input_ids, grid, None) + offset
        out = self.backbone(
            input_ids=input_ids,
            inputs_embeds=self._ray_embeds(input_ids, ray_map),
            attention_mask=mask,
            position_ids=positions,
            pixel_values=pixels,
            image_grid_thw=grid,
            cache=cache,
            use_cache=True,
            logits_to_keep=1,
        )
        return out.logits[0, -1], out.cache, int(positions.max()) + 1

    def encode_context(self, batch: dict[str, Any]) -> QwenContextCache:
        """The context of ``batch`` (its query fields are not needed). Its prefix is computed
        here when it fits ``max_context``, else on first use of a ``select``ion."""
        if "context_start" not in batch and "query_obs" not in batch:
            raise ValueError("encode_context needs context_start (or, for mv / exp, query_obs)")
        keys = (*CONTEXT_KEYS, "query_obs", "instruction", "camera")
        context = QwenContextCache(self, {k: batch[k] for k in keys if k in batch})
        n_clips = len(batch["context_start"][0]) if "context_start" in batch else 0
        if self.variant != "icwm" or n_clips <= self.builder.max_context:
            context.prefixes()
        return context

    @torch.no_grad()
    def encode_prefixes(self, batch: dict[str, Any]) -> list[PrefixCache]:
        """One PrefixCache per batch row: the key/values of everything before the query."""
        caches = []
        for row in batch_rows(_with_placeholder_query(batch)):
            enc = self.builder.encode(row, False, self.ablation)
            prefix_ids = enc.ids[: enc.prefix_len]
            _, cache, next_pos = self._prefill(prefix_ids, enc.images[:-1], 0, None)
            caches.append(PrefixCache(prefix_ids, cache, next_pos, self.ablation))
        return caches

    @torch.no_grad()
    def generate(
        self,
        batch: dict[str, Any],
        context_cache: QwenContextCache | list[PrefixCache] | None = None,
        max_new_tokens: int | None = None,
        min_new_tokens: int = 0,
        extras: dict[str, torch.Tensor] | None = None,
    ) -> list[list[int]]:
        """Greedy action ids per row (0 .. V-1), stopping at the end token (not before
        ``min_new_tokens``: benchmarks fix the decoded length that way). Its actions are
        in the world frame: ``extras`` receives nothing.

        Rows are decoded one at a time (each has its own prefix and lengths, so no padding
        enters the cached path). A single PrefixCache is shared by all rows.
        """
        # The end token is not counted: at most max_action_tokens action ids per row.
        max_new = min(max_new_tokens or self.max_action_tokens, self.max_action_tokens)
        rows = batch_rows(batch)
        if isinstance(context_cache, QwenContextCache):
            context_cache = context_cache.prefixes()
        if context_cache is not None and len(context_cache) not in (1, len(rows)):
            raise ValueError(
                f"context_cache has {len(context_cache)} entries for a batch of {len(rows)} "
                "rows: pass one per row or one shared by all"
            )
        results = []
        for b, row in enumerate(rows):
            enc = self.builder.encode(row, False, self.ablation)
            rays = row["ray_map"][None] if "ray_map" in row else None
            if context_cache is None:
                logits, cache, pos = self._prefill(enc.ids, enc.images, 0, None, rays, enc)
            else:
                prefix = context_cache[b if len(context_cache) > 1 else 0]
                if prefix.ablation != self.ablation:
                    raise ValueError(
                        f"the context cache was built with ablation {prefix.ablation!r}, the "
                        f"model now applies {self.ablation!r}: re-encode the context"
                    )
                suffix, query_image = enc.ids[enc.prefix_len :], enc.images[-1:]
                cache = copy.deepcopy(prefix.cache)  # the prefix stays reusable
                logits, cache, pos = self._prefill(
                    suffix, query_image, prefix.next_position, cache, rays
                )
            results.append(self._greedy(logits, cache, pos, max_new, min_new_tokens))
        return results

    def _greedy(
        self, logits: torch.Tensor, cache: Any, position: int, max_new: int, min_new: int = 0
    ) -> list[int]:
        allowed = self.vocab.allowed_ids.to(logits.device)  # [V + 1]: actions, then end
        tokens: list[int] = []
        for _ in range(max_new):
            choices = allowed if len(tokens) >= min_new else allowed[:-1]
            choice = int(choices[logits[choices].argmax()])
            if choice == self.vocab.end_id:
                break
            tokens.append(choice)
            if len(tokens) == max_new:
                break
            step = torch.tensor([[choice]], device=self.device)
            positions = torch.full((3, 1, 1), position, dtype=torch.long, device=self.device)
            position += 1
            out = self.backbone(input_ids=step, position_ids=positions, cache=cache, use_cache=True)
            logits, cache = out.logits[0, -1], out.cache
        return self.vocab.to_actions(tokens)


def _with_placeholder_query(batch: dict[str, Any]) -> dict[str, Any]:
    """encode_context needs only the clips; stand in a blank query where none is given."""
    if "query_obs" in batch:
        return batch
    n = len(batch["context_start"])
    size = tuple(torch.as_tensor(batch["context_start"]).shape[-2:]) if n else (28, 28)
    filled = {  # the clips' own size: the query image is never part of the prefix
        "query_obs": torch.zeros(n, 3, *size, dtype=torch.uint8),
        "instruction": [""] * n,
        "camera": batch.get("camera", torch.zeros(n, 2)),
    }
    return {**batch, **filled}
