"""The small CPU backbone: pi(action tokens | N clips, query obs, instruction).

Sequence (one row)::

    [clip_1 ... clip_N] [query obs, instruction words, (proprio), <act>] a_1 ... a_L

``fused`` clips are ``clip_tokens`` tokens from one MLP over the clip; ``separate`` clips
are the paper's ``[o_s tokens, a token, o_e tokens]``. Learned type embeddings mark the
parts; context tokens get no clip-index embedding (the clips are a set, N can change at
evaluation time). The head covers the action vocabulary plus an end token only, so greedy
decoding is constrained to action ids by construction. mv, exp and icwm build exactly the
same modules (equal parameter counts); mv and exp just never receive clips. exp_ray is mv
plus the query camera's ray map read at the image keypoints (``ObsEncoder``), which widens
the observation MLP's first layer by 6K inputs. With ``ray_estimate`` the other variants
predict those rays (``icwm.models.ray_estimate``) and read the prediction there instead.
"""

from __future__ import annotations

import dataclasses
from typing import Any

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from icwm.geometry import actions_about_z
from icwm.models.base import ActionModel, action_token_batch, as_tensor
from icwm.models.cache import ContextCache
from icwm.models.calibration import InContextCalibration, clip_motion, context_jacobian
from icwm.models.config import ModelConfig
from icwm.models.encoders import ActionEmbedding, FusedClipEncoder, ObsEncoder
from icwm.models.ray_estimate import RayEstimator
from icwm.models.small_rays import RayInputs
from icwm.models.text import InstructionEmbedding, WordTokenizer, camera_text
from icwm.models.transformer import KV, Decoder, concat_kv

# Type embedding rows.
CLIP, CLIP_START, CLIP_ACTION, CLIP_END, QUERY, INSTRUCTION, PROPRIO, ACTION = range(8)


class SmallICWM(RayInputs, ActionModel):
    reads_context_pool = True  # encode_context accepts a shared pool + context_index

    def __init__(self, cfg: ModelConfig, tokenizer: Any):
        super().__init__()
        if cfg.backbone != "small":
            raise ValueError(f"SmallICWM needs backbone='small', got {cfg.backbone!r}")
        self.cfg, self.variant, self.tokenizer = cfg, cfg.variant, tokenizer
        self.action_vocab = int(tokenizer.vocab_size)
        self.end_id = self.action_vocab  # the head's last row
        d = cfg.small.d_model

        self.obs_encoder = ObsEncoder(cfg)
        if cfg.small.clip_layout == "fused":
            self.clip_encoder = FusedClipEncoder(cfg, self.obs_encoder.feature_dim)
            self.tokens_per_clip = cfg.small.clip_tokens
        else:
            self.clip_action = ActionEmbedding(cfg)
            self.tokens_per_clip = 2 * cfg.image_tokens + 1
        self.clip_slot = nn.Embedding(self.tokens_per_clip, d)  # position inside one clip
        self.words = WordTokenizer(cfg.small.instruction_vocab)
        self.instruction = InstructionEmbedding(len(self.words), d, cfg.small.number_frequencies)
        self.proprio = nn.Linear(cfg.proprio_dim, d) if cfg.use_proprio else None
        self.type_embedding = nn.Embedding(8, d)
        self.calibration = (
            InContextCalibration(
                self.obs_encoder.feature_dim,
                d,
                cfg.small.calibration_heads,
                cfg.small.calibration_ridge,
            )
            if cfg.small.context_calibration
            else None
        )
        self.ray_estimator = (
            RayEstimator(
                self.obs_encoder.feature_dim,
                self.obs_encoder.n_points,
                cfg.small.keypoint_hidden,
                form=cfg.small.ray_estimate_form,
                image_size=cfg.image_size,
                align_corners=cfg.obs_mode == "rgb",  # as ObsEncoder.rays_at_points reads
            )
            if cfg.estimates_rays
            else None
        )
        self.query_len = (
            cfg.image_tokens
            + cfg.small.max_instruction_words
            + int(cfg.use_proprio)
            + int(cfg.small.context_calibration)
            + 1
        )
        self.tail_position = nn.Embedding(self.query_len + cfg.max_action_tokens, d)
        self.action_embedding = nn.Embedding(self.action_vocab + 1, d)
        self.decoder = Decoder(d, cfg.small.n_layer, cfg.small.n_head, cfg.small.dropout)
        self.head = nn.Linear(d, self.action_vocab + 1, bias=False)
        self.apply(_init_weights)
        # The observation-to-token MLP keeps PyTorch's default (fan-in) init: at std 0.02
        # two stacked layers shrink the encoder's keypoints to tokens ~3x below the type
        # embeddings they are added to. With it (and a pretrained encoder) RGB EXP left
        # the marginal-token plateau after ~400 steps (2026-12-13, docs/quickstart.md).
        for layer in self.obs_encoder.to_tokens:
            if isinstance(layer, nn.Linear):
                layer.reset_parameters()

    # ---- context --------------------------------------------------------------------
    def encode_context(self, batch: dict[str, Any]) -> ContextCache:
        """Clips of ``batch`` -> ContextCache with tokens and the key/value prefix.

        Reads context_start [B, N, ...obs], context_actions [B, N, Kc, 7], context_end and
        context_mask [B, N] (optional, default all valid). N may be 0, and may exceed
        ``max_context`` (no parameter depends on N): a whole probe pool can be encoded once
        and ``ContextCache.select`` draws from it. With ``context_index`` [B, n] the clip
        tensors are one shared pool [1, P, ...] and row b reads clips ``context_index[b]``
        (``icwm.train.batches.SharedContextPool``: each pool clip is encoded once).
        """
        if batch.get("context_index") is not None:
            index = as_tensor(batch["context_index"], self.device).long()
            pool = self._clip_cache({k: v for k, v in batch.items() if k != "context_index"})
            if pool.per_clip:  # a clip's keys/values are its own: run the pool once, gather
                pool = self.run_context(pool)
            # causal: select drops the prefix, so it is run once, on the selection
            return self.run_context(pool.expand(len(index)).select(index))
        return self.run_context(self._clip_cache(batch))

    def _clip_cache(self, batch: dict[str, Any]) -> ContextCache:
        """The clips' transformer inputs, prefix not run yet (``kv`` None)."""
        cfg, device = self.cfg, self.device
        start = as_tensor(batch["context_start"], device)
        actions = as_tensor(batch["context_actions"], device).float()
        end = as_tensor(batch["context_end"], device)
        b, n = actions.shape[:2]
        if actions.shape[2:] != (cfg.clip_steps, 7):
            raise ValueError(
                f"context_actions has shape {tuple(actions.shape)}, expected "
                f"[B, N, clip_steps={cfg.clip_steps}, 7]"
            )
        mask = batch.get("context_mask")
        valid = (
            torch.ones(b, n, dtype=torch.bool, device=device)
            if mask is None
            else as_tensor(mask, device).bool()
        )
        # One encoder call for every clip image (start and end frames together). Frozen
        # features precomputed for the batch (icwm.train.features) stand in for the images.
        if batch.get("context_start_features") is not None:
            start = as_tensor(batch["context_start_features"], device)
            end = as_tensor(batch["context_end_features"], device)
            joined = torch.cat([start.flatten(0, 1), end.flatten(0, 1)])
            self.obs_encoder.check_features(joined, "context_start/end_features")
            features, tokens = self.obs_encoder(features=joined)
        else:
            self.obs_encoder.check(start, "context_start")
            self.obs_encoder.check(end, "context_end")
            images = torch.cat([start.flatten(0, 1), end.flatten(0, 1)])
            features, tokens = self.obs_encoder(images)
        f_start, f_end = features[: b * n], features[b * n :]
        t_start, t_end = tokens[: b * n], tokens[b * n :]
        if cfg.small.clip_layout == "fused":
            clip = self.clip_encoder(f_start, actions.flatten(0, 1), f_end)
            types = torch.full((self.tokens_per_clip,), CLIP, device=device)
        else:
            clip = torch.cat([t_start, self.clip_action(actions.flatten(0, 1)), t_end], dim=1)
            tpi = cfg.image_tokens
            types = torch.tensor(
                [CLIP_START] * tpi + [CLIP_ACTION] + [CLIP_END] * tpi, device=device
            )
        clip = clip + self.type_embedding(types) + self.clip_slot.weight
        motion, moves = None, None
        if self.calibration is not None or cfg.small.context_jacobian or cfg.small.ray_estimate:
            motion, moves = clip_motion(
                f_start.view(b, n, f_start.shape[-1]), f_end.view(b, n, f_end.shape[-1]), actions
            )
        return ContextCache(
            clip.view(b, n, self.tokens_per_clip, cfg.small.d_model),
            valid,
            None,
            cfg.small.context_attention == "per_clip",
            motion,
            moves,
        )

    def run_context(self, cache: ContextCache) -> ContextCache:
        """Fill ``cache.kv`` (the transformer prefix) if it is missing."""
        if cache.kv is not None:
            return cache
        b, n, tpc, d = cache.clip_tokens.shape
        valid = cache.token_valid
        s = n * tpc
        eye = torch.eye(s, dtype=torch.bool, device=valid.device)
        if cache.per_clip:
            clip_id = torch.arange(n, device=valid.device).repeat_interleave(tpc)
            structure = clip_id[:, None] == clip_id[None, :]
        else:
            structure = torch.ones(s, s, dtype=torch.bool, device=valid.device).tril()
        allowed = (structure[None] & valid[:, None, :]) | eye[None]
        _, kv = self.decoder(cache.clip_tokens.reshape(b, s, d), allowed)
        return dataclasses.replace(cache, kv=kv)

    # ---- query part ---------------------------------------------------------------------
    def instruction_texts(self, batch: dict[str, Any]) -> list[str]:
        texts = list(batch["instruction"])
        if self.variant == "exp":
            camera = as_tensor(batch["camera"], torch.device("cpu")).float().view(len(texts), 2)
            texts = [
                f"{t} {camera_text(float(az), float(el))}"
                for t, (az, el) in zip(texts, camera, strict=True)
            ]
        return texts

    def query_tokens(
        self,
        batch: dict[str, Any],
        context: ContextCache | None = None,
        extras: dict[str, torch.Tensor] | None = None,
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """-> tokens [B, query_len, d] and key validity [B, query_len]. ``context`` (the
        run cache, batch B) feeds the calibration token (without it that token is masked)
        and the ray estimate. ``extras``, when given, receives ``ray_loss`` (the estimate's
        mean squared error against ``batch['ray_map']``, where the batch has one)."""
        cfg, device = self.cfg, self.device
        precomputed = batch.get("query_features") is not None
        query = as_tensor(batch["query_features" if precomputed else "query_obs"], device)
        if precomputed:
            self.obs_encoder.check_features(query, "query_features")
            features = query
        else:
            self.obs_encoder.check(query, "query_obs")
            features = self.obs_encoder.encode(query)
        b = len(query)
        point_rays = self._point_rays(features, batch, context, extras)
        obs = self.obs_encoder.tokens(features, point_rays, self.context_jacobian(context))
        obs = obs + self.type_embedding.weight[QUERY]
        ids, values = self.words.encode(
            self.instruction_texts(batch), cfg.small.max_instruction_words
        )
        ids, values = ids.to(device), values.to(device)
        words = self.instruction(ids, values) + self.type_embedding.weight[INSTRUCTION]
        parts, valid = (
            [obs, words],
            [torch.ones(b, obs.shape[1], dtype=torch.bool, device=device), ids != 0],
        )
        if self.calibration is not None:
            usable = context is not None and context.clip_motion is not None
            if usable:
                token = self.calibration(
                    features.float(), context.clip_motion, context.clip_moves, context.clip_valid
                )
                seen = context.clip_valid.any(1)
            else:
                token = torch.zeros(b, 1, cfg.small.d_model, device=device)
                seen = torch.zeros(b, dtype=torch.bool, device=device)
            parts.append(token + self.type_embedding.weight[CLIP])
            valid.append(seen[:, None])
        if self.proprio is not None:
            proprio = as_tensor(batch["proprio"], device).float().view(b, -1)
            parts.append(self.proprio(proprio)[:, None] + self.type_embedding.weight[PROPRIO])
            valid.append(torch.ones(b, 1, dtype=torch.bool, device=device))
        parts.append(self.type_embedding.weight[ACTION].expand(b, 1, -1))  # <act>: predicts a_1
        valid.append(torch.ones(b, 1, dtype=torch.bool, device=device))
        x = torch.cat(parts, dim=1)
        return x + self.tail_position.weight[: x.shape[1]], torch.cat(valid, dim=1)

    def context_jacobian(self, context: ContextCache | None) -> torch.Tensor | None:
        """[B, K, 6] per-keypoint Jacobians fit on the context's clips (``context_jacobian``
        models given clips), else None (the encoder reads zeros)."""
        if not self.cfg.small.context_jacobian or context is None or context.clip_motion is None:
            return None
        return context_jacobian(
            context.clip_motion.float(),
            context.clip_moves.float(),
            context.clip_valid,
            self.obs_encoder.n_points,
            self.cfg.small.jacobian_ridge,
        )

    def embed_actions(self, ids: torch.Tensor, offset: int) -> torch.Tensor:
        """Action ids [B, L] at tail positions offset.. -> [B, L, d]."""
        positions = self.tail_position.weight[offset : offset + ids.shape[1]]
        return self.action_embedding(ids) + self.type_embedding.weight[ACTION] + positions

    def _context_for(self, batch: dict[str, Any], cache: ContextCache | None, b: int):
        """(the run context cache or None, past kv, past key validity [B, S])."""
        if self.variant != "icwm":
            return None, None, torch.zeros(b, 0, dtype=torch.bool, device=self.device)
        cache = self.encode_context(batch) if cache is None else self.run_context(cache)
        cache = cache.expand(b)
        return cache, cache.kv, cache.token_valid

    def _run_tail(self, x, valid, past, past_valid) -> tuple[torch.Tensor, list[KV]]:
        t = x.shape[1]
        causal = torch.ones(t, t, dtype=torch.bool, device=x.device).tril()
        eye = torch.eye(t, dtype=torch.bool, device=x.device)
        own = (causal[None] & valid[:, None, :]) | eye[None]
        allowed = torch.cat([past_valid[:, None, :].expand(-1, t, -1), own], dim=2)
        return self.decoder(x, allowed, past)

    # ---- training -------------------------------------------------------------------------
    def forward(
        self,
        batch: dict[str, Any],
        context_cache: ContextCache | None = None,
        extras: dict[str, torch.Tensor] | None = None,
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """-> logits [B, L+1, V+1] predicting (a_1 .. a_L, end), targets [B, L+1] (-100 pad).
        ``extras`` receives auxiliary losses (``query_tokens``)."""
        tokens = batch.get("action_tokens")
        if tokens is None:
            tokens = action_token_batch(self.tokenizer, self._target_actions(batch))
        tokens = as_tensor(tokens, self.device).long()
        b, length = tokens.shape
        if length > self.cfg.max_action_tokens:
            raise ValueError(
                f"{length} action tokens exceed max_action_tokens={self.cfg.max_action_tokens}"
            )
        if (
            (tokens >= self.action_vocab) | (tokens < -100) | ((tokens < 0) & (tokens != -100))
        ).any():
            raise ValueError(
                f"action_tokens must be ids in [0, {self.action_vocab}) or -100 padding"
            )
        context, past, past_valid = self._context_for(batch, context_cache, b)
        x_q, valid_q = self.query_tokens(batch, context, extras)
        real = tokens != -100
        x = torch.cat([x_q, self.embed_actions(tokens.clamp(min=0), x_q.shape[1])], dim=1)
        out, _ = self._run_tail(x, torch.cat([valid_q, real], 1), past, past_valid)
        logits = self.head(out[:, x_q.shape[1] - 1 :])
        targets = torch.cat([tokens, torch.full((b, 1), -100, device=self.device)], dim=1)
        targets[torch.arange(b, device=self.device), real.sum(1)] = self.end_id
        return logits, targets

    def _target_actions(self, batch: dict[str, Any]):
        """The chunks [B, T, 7] to predict: ``batch["actions"]``, in each row's camera yaw
        frame under ``action_frame="camera_yaw"`` (as ``ActionTokenCollate(yaw_frame)``)."""
        actions = batch["actions"]
        if self.cfg.small.action_frame == "world":
            return actions
        if batch.get("camera_params") is None:
            raise ValueError(
                "action_frame='camera_yaw' trains on actions in the camera's yaw frame: "
                "the batch needs camera_params [B, 4] (icwm.train.batches.RayMapCollate)"
            )
        cpu = torch.device("cpu")
        azimuth = as_tensor(batch["camera_params"], cpu).double()[:, 0].numpy()
        return actions_about_z(np.asarray(as_tensor(actions, cpu)), -azimuth)

    def loss(self, batch: dict[str, Any]) -> torch.Tensor:
        extras: dict[str, torch.Tensor] = {}
        logits, targets = self(batch, extras=extras)
        loss = F.cross_entropy(logits.flatten(0, 1), targets.flatten(), ignore_index=-100)
        if self.ray_estimator is None:
            return loss
        if "ray_loss" not in extras:
            raise ValueError(
                "ray_estimate trains the ray estimate against batch['ray_map'] [B, 6, H, W] "
                "(icwm.train.batches.RayMapCollate); this batch has none"
            )
        return loss + self.cfg.small.ray_estimate_weight * extras["ray_loss"]

    # ---- inference ------------------------------------------------------------------------
    @torch.no_grad()
    def generate(
        self,
        batch: dict[str, Any],
        context_cache: ContextCache | None = None,
        max_new_tokens: int | None = None,
        min_new_tokens: int = 0,
        extras: dict[str, torch.Tensor] | None = None,
    ) -> list[list[int]]:
        """Greedy ids per row, without the end token. Incremental: one token per decoder call
        against the key/values of the context and of everything generated so far.
        ``min_new_tokens`` suppresses the end token before that many ids (fixed-length
        generation for latency measurements); ``extras`` as ``ActionModel.generate``."""
        limit = min(max_new_tokens or self.cfg.max_action_tokens, self.cfg.max_action_tokens)
        b = len(batch["query_obs"])
        context, past, past_valid = self._context_for(batch, context_cache, b)
        x_q, valid_q = self.query_tokens(batch, context, extras)
        out, kv = self._run_tail(x_q, valid_q, past, past_valid)
        kv = kv if past is None else concat_kv(past, kv)
        valid = torch.cat([past_valid, valid_q], dim=1)
        ids = torch.empty(b, 0, dtype=torch.long, device=self.device)
        done = torch.zeros(b, dtype=torch.bool, device=self.device)
        for step in range(limit + 1):
            logits = self.head(out[:, -1])
            if step < min_new_tokens:
                logits[:, self.end_id] = float("-inf")
            next_id = logits.argmax(-1)
            next_id = torch.where(done, self.end_id, next_id)
            if step == limit:  # out of budget: the row ends here
                break
            done = done | (next_id == self.end_id)
            if done.all():
                break
            ids = torch.cat([ids, next_id[:, None]], dim=1)
            x = self.embed_actions(next_id[:, None], x_q.shape[1] + step)
            valid = torch.cat([valid, torch.ones(b, 1, dtype=torch.bool, device=self.device)], 1)
            out, new = self.decoder(x, valid[:, None, :], kv)
            kv = concat_kv(kv, new)
        return [[int(i) for i in row if i != self.end_id] for row in ids.tolist()]

    @property
    def device(self) -> torch.device:
        return self.head.weight.device


def _init_weights(module: nn.Module) -> None:
    if isinstance(module, nn.Linear):
        nn.init.normal_(module.weight, std=0.02)
        if module.bias is not None:
            nn.init.zeros_(module.bias)
    elif isinstance(module, nn.Embedding):
        nn.init.normal_(module.weight, std=0.02)
