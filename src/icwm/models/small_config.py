"""SmallBackboneConfig: the settings of the small CPU backbone (``icwm.models.small``).

``ModelConfig.small`` holds them: the transformer's width and depth, the observation and
clip encoders, the in-context calibration token and the instruction vocabulary. Qwen
ignores all of them (its own settings are ``ModelConfig.qwen``, ``icwm.models.qwen.config``).
"""

from __future__ import annotations

import dataclasses
from typing import Literal, get_args

from icwm.errors import check_fields
from icwm.hashing import hashed_if_set

ClipLayout = Literal["fused", "separate"]
RayPolicyInput = Literal["estimate", "noisy_truth", "noisy_camera"]
RayEstimateForm = Literal["rays", "camera"]
ContextAttention = Literal["per_clip", "causal"]
ActionFrame = Literal["world", "camera_yaw"]
CLIP_LAYOUTS, CONTEXT_ATTENTIONS = get_args(ClipLayout), get_args(ContextAttention)
ACTION_FRAMES = get_args(ActionFrame)
RAY_POLICY_INPUTS, RAY_ESTIMATE_FORMS = get_args(RayPolicyInput), get_args(RayEstimateForm)


# Words of the tabletop instructions (colors, objects, verbs) and of the EXP camera text.
# Deterministic, so a model rebuilt from its config has the same embedding rows; words
# outside it map to <unk>, numbers to <num> (see icwm.models.text).
DEFAULT_INSTRUCTION_VOCAB: tuple[str, ...] = tuple(
    sorted(
        set(
            [
                "a",
                "above",
                "and",
                "at",
                "azimuth",
                "basket",
                "bin",
                "black",
                "block",
                "blue",
                "bowl",
                "box",
                "camera",
                "cube",
                "cylinder",
                "elevation",
                "gray",
                "green",
                "gripper",
                "in",
                "into",
                "it",
                "move",
                "of",
                "on",
                "onto",
                "orange",
                "pick",
                "place",
                "plate",
                "purple",
                "push",
                "put",
                "red",
                "reach",
                "the",
                "to",
                "toward",
                "white",
                "yellow",
                "zone",
            ]
        )
    )
)


@dataclasses.dataclass(frozen=True)
class SmallBackboneConfig:
    """The small backbone's architecture (``--model.small.d-model 64`` on the CLI)."""

    # Context. fused = one clip encoder over [enc(o_s), a, enc(o_e), enc(o_e)-enc(o_s)]
    # (what learns on a CPU); separate = the paper's tokens for o_s, a and o_e.
    clip_layout: ClipLayout = "fused"
    clip_tokens: int = 1  # tokens a fused clip emits
    clip_delta: bool = True  # fused: also feed enc(o_e) - enc(o_s)
    # fused: also feed the outer product of the clip's summed action (6 motion dims) with
    # enc(o_e) - enc(o_s). The image motion is close to linear in the commanded motion with
    # a matrix set by the viewpoint (a least-squares fit of it named the training view of
    # 5 random keypoint probes 100% of the time); the products make that matrix linear in
    # the clip encoder's input instead of something its MLP has to discover.
    clip_bilinear: bool = False
    # per_clip: a context token sees only its own clip, so each clip's key/values can be
    # cached once per pool clip and any resampled subset reused; causal: the plain prefix.
    context_attention: ContextAttention = "per_clip"
    # One more query token: a ridge regression of the clips' commands on their feature
    # motions, applied to learned directions of the query's features (the command that
    # this camera's clips say moves the image that way; icwm.models.calibration). Every
    # variant builds it (equal parameters); only a model given clips can use it.
    context_calibration: bool = False
    calibration_heads: int = 4
    calibration_ridge: float = 0.1  # relative to the clips' mean squared feature motion
    # The in-context Jacobian: per image keypoint, a ridge fit over the clips of how far it
    # moved per commanded translation ([K, 2, 3]), read by the observation MLP beside each
    # keypoint's position, where exp_ray reads the camera's rays (icwm.models.calibration).
    # It is the camera's projection at the gripper measured by the robot's own motion. Every
    # variant builds the wider layer (equal parameters); without clips it reads zeros.
    context_jacobian: bool = hashed_if_set(False)
    jacobian_ridge: float = hashed_if_set(0.1)  # relative to the clips' mean squared command
    # Estimated rays: mv, exp and icwm predict the query camera's per-keypoint rays (from
    # the query's features, and icwm also from its clips) and read the prediction where
    # exp_ray reads the true rays; training fits it to the true ray map as an auxiliary
    # loss (weight ray_estimate_weight), evaluation never gives one (icwm.models.
    # ray_estimate). exp_ray keeps reading the true map and builds no estimator.
    ray_estimate: bool = hashed_if_set(False)
    ray_estimate_weight: float = hashed_if_set(1.0)
    # "rays": the estimator predicts the K rays freely. "camera": it predicts the orbit
    # camera (azimuth, elevation, distance, fov) and the rays follow in closed form at the
    # keypoints, so every estimate is some real camera's (icwm.models.ray_estimate).
    ray_estimate_form: RayEstimateForm = hashed_if_set("rays")
    # What the policy reads in that slot while training. "estimate": its own estimate (the
    # policy loss reaches the estimator too). "noisy_truth": the true rays plus Gaussian
    # noise of std ray_truth_noise, so the slot can only mean the camera; the estimator
    # learns from the auxiliary loss alone and takes the truth's place at evaluation (the
    # privileged-teacher recipe of rapid motor adaptation). mv and icwm train alike.
    # "noisy_camera": the rays of the true camera moved at random (std ray_camera_noise:
    # azimuth deg, elevation deg, distance m, fov deg; plus ray_truth_noise), the error an
    # estimate of the camera makes, so the policy learns how far to trust the slot.
    ray_policy_input: RayPolicyInput = hashed_if_set("estimate")
    ray_truth_noise: float = hashed_if_set(0.15)
    ray_camera_noise: tuple[float, float, float, float] = hashed_if_set((8.0, 4.0, 0.05, 2.0))
    # The frame of the action chunk. "world": the robot's base frame. "camera_yaw": the
    # base frame turned by the azimuth of the camera the ray slot describes, and the slot's
    # rays turned with it, so an azimuth no training camera had is no new input to the
    # policy: the azimuth only turns its output back to the world (icwm.geometry.
    # actions_about_z). Each model turns by what it knows of the camera: its estimate
    # (mv and exp from the frame, icwm from its clips, or the clips' geometry), exp_ray
    # by the true camera. Training targets are turned by the true azimuth (a
    # training-time target, as the ray map is). Needs ray_estimate_form="camera".
    action_frame: ActionFrame = hashed_if_set("world")

    # Transformer decoder.
    d_model: int = 128
    n_layer: int = 4
    n_head: int = 4
    dropout: float = 0.0

    # Observation encoders.
    conv_channels: tuple[int, ...] = (16, 32, 32)
    spatial_keypoints: int = 16  # learned spatial-softmax keypoints per image (rgb)
    # rgb: keep the conv stem and its spatial softmax fixed (no gradient, no backward
    # pass), as a pretrained vision tower is often kept frozen; needs an encoder_init.
    # The stem's backward pass was most of an RGB step's cost on the CPU.
    freeze_image_encoder: bool = False
    tokens_per_image: int = 1
    keypoint_hidden: int = 128  # MLP width of the keypoints-mode encoder
    # keypoints: Fourier features sin/cos(2^k pi x), k < keypoint_frequencies, of every
    # coordinate beside the raw value (0: raw coordinates only)
    keypoint_frequencies: int = 0
    # keypoints: one token per keypoint (an MLP of its coordinates plus a learned embedding
    # of its index) instead of ``tokens_per_image`` tokens from one MLP over all K points
    keypoint_tokens: bool = False

    # Instruction.
    instruction_vocab: tuple[str, ...] = DEFAULT_INSTRUCTION_VOCAB
    max_instruction_words: int = 16
    number_frequencies: int = 8  # Fourier features of a <num> value

    def __post_init__(self) -> None:
        check_fields(
            self,
            {"clip_layout": CLIP_LAYOUTS, "context_attention": CONTEXT_ATTENTIONS,
             "ray_policy_input": RAY_POLICY_INPUTS, "ray_estimate_form": RAY_ESTIMATE_FORMS,
             "action_frame": ACTION_FRAMES},
            positive=("clip_tokens", "d_model", "n_layer", "n_head", "spatial_keypoints",
                      "tokens_per_image", "keypoint_hidden", "max_instruction_words",
                      "number_frequencies"),
        )  # fmt: skip
        if self.d_model % self.n_head:
            raise ValueError(f"d_model={self.d_model} must be divisible by n_head={self.n_head}")
        if not 0.0 <= self.dropout < 1.0:
            raise ValueError(f"dropout must be in [0, 1), got {self.dropout}")
        if not self.conv_channels or min(self.conv_channels) < 1:
            raise ValueError(f"conv_channels must be positive, got {self.conv_channels}")
        if self.ray_estimate_weight < 0:
            raise ValueError(f"ray_estimate_weight must be >= 0, got {self.ray_estimate_weight}")
        if min(self.ray_camera_noise) < 0:
            raise ValueError(f"ray_camera_noise must be >= 0, got {self.ray_camera_noise}")
        if self.ray_truth_noise < 0:
            raise ValueError(f"ray_truth_noise must be >= 0, got {self.ray_truth_noise}")
        if self.ray_policy_input != "estimate" and not self.ray_estimate:
            raise ValueError(
                f"ray_policy_input={self.ray_policy_input!r} needs ray_estimate=True (the "
                "estimate replaces the truth at evaluation)"
            )
        if self.ray_estimate_form != "rays" and not self.ray_estimate:
            raise ValueError(
                f"ray_estimate_form={self.ray_estimate_form!r} shapes the ray estimator: "
                "set ray_estimate=True too"
            )
        if self.action_frame != "world" and not (
            self.ray_estimate and self.ray_estimate_form == "camera"
        ):
            raise ValueError(
                f"action_frame={self.action_frame!r} turns the actions by the estimated "
                "camera's azimuth: set ray_estimate=True and ray_estimate_form='camera'"
            )
        if self.jacobian_ridge <= 0:
            raise ValueError(f"jacobian_ridge must be > 0, got {self.jacobian_ridge}")
        if self.calibration_heads < 1 or self.calibration_ridge <= 0:
            raise ValueError(
                f"need calibration_heads >= 1 and calibration_ridge > 0, got "
                f"{self.calibration_heads}, {self.calibration_ridge}"
            )
        if self.clip_bilinear and self.clip_layout != "fused":
            raise ValueError("clip_bilinear feeds the fused clip encoder: clip_layout='fused' only")
