"""Stage 3: the HMEF diffusion planner (hierarchical multi-expert fusion; paper §3.4, appendix A.2).

Data flow (shapes per scene batch; ``E`` active experts, ``T`` = 8 planned poses, ``d`` = HMEF width)::

    frozen Stage 2 VLM  -> expert tokens sem/geo/dyn/traj (B, n_e, d_vlm), ctx (B, L_ctx, d_vlm)
    frozen teachers     -> current-frame JEPA (B, n_j, d_jepa) and geometric (B, n_g, d_geo) tokens
                           (all bundled, ego state included, in :class:`HMEFFeatures`; cacheable)

    encode_condition:   one Perceiver per scene source -> C (B, Lc, d)       clean scene stream
                        per expert: proj -> bidirectional transformer -> per-step average -> F (B, E, T, d)
                        history MLP + status MLP -> fused ego vector (B, d)
    denoise_step(x_τ, τ):
                        R_{e,t} = W_a x_τ,t + F_{e,t} + ego + e_τ + pos_t + expert_e   (B, E·T, d)
                        two-stream blocks: joint attention over [C; R], stream-specific FFNs (adaLN on e_τ)
                        per-expert heads -> Â_e (B, E, T, 3);  Ā = Σ_e α_e Â_e, α = softmax(w)

Flow convention (paper eq. A_τ = (1−τ)·ε + τ·A_norm): τ = 0 is noise, τ = 1 is data. The model
predicts the clean trajectory; the velocity along τ is ``v = dA_τ/dτ = A − ε = (x̂0 − x_τ)/(1−τ)``.
Sampling integrates Euler steps on the uniform grid τ_k = k/K, k = 0..K (K = 5/10/20). In the
RL report's σ convention (σ = 1 − τ, ``v_σ = ε − x0``) the same quantities are σ = 1 − τ and
``v_σ = −velocity``.

Chains. By default (``chain="shared"``) the experts share ONE noisy chain: every expert reads the
same x_τ, each predicts Â_e, and the step moves along the velocity of the fused prediction Ā. This
gives one Markov chain in (T, 3) whose step means depend on all experts, which is what the RL
policy needs (one log-density per step, fusion is inside the mean). ``chain="per_expert"`` keeps
one chain per expert (x of shape (B, E, T, 3), each stepped with its own Â_e); the plan is the
α-fusion of the final states. Training is the same in both modes.

The action expert (``HMEFConfig.planner = "ae"``, Table 5's "VLM+AE"): the same network with one
branch named ``ae``. C is one Perceiver over the VLM's whole hidden-state sequence (ctx, then every
expert group's tokens) with 3 x ``n_latents`` latents, as many as HMEF's three sources give; there are no per-step
expert features (F = 0), no teacher sources and α = 1.
It stands in for ReCogDrive's action expert on the same frozen VLM, so Table 5 compares conditionings.
``planner = "ae-seq"`` is the same head without the Perceiver: C is the VLM sequence itself, one
token per hidden state (LayerNorm + Linear), and the joint attention masks its padding.

Everything in the action space is normalised to [−1, 1] per coordinate with ranges from the
training split (:class:`ActionNormalizer`, saved as buffers in the checkpoint).

Modules: :mod:`~coworld_rl.models.hmef.config` (settings), :mod:`~coworld_rl.models.hmef.features`
(the frozen inputs), :mod:`~coworld_rl.models.hmef.layers` (network blocks),
:mod:`~coworld_rl.models.hmef.model` (the network, its sampler and loss),
:mod:`~coworld_rl.models.hmef.planner` (the planner and its checkpoint loading).
"""

from coworld_rl.models.hmef.config import EXPERTS, SCENE_SOURCES, HMEFConfig, InputDims, full, tiny
from coworld_rl.models.hmef.features import (
    HMEFFeatures,
    clear_feature_memo,
    compute_features,
    compute_features_for,
    concat_features,
    ego_from_batch,
    frozen_key,
    input_dims,
    scene_key,
)
from coworld_rl.models.hmef.layers import (
    ActionNormalizer,
    ExpertEncoder,
    JointBlock,
    PerceiverCompressor,
    step_assignment,
    timestep_embedding,
)
from coworld_rl.models.hmef.model import HMEF, Condition, StepOutput, scene_noise, time_grid
from coworld_rl.models.hmef.planner import HMEFPlanner, frozen_parents, load_hmef, load_planner

__all__ = [
    "EXPERTS",
    "HMEF",
    "SCENE_SOURCES",
    "ActionNormalizer",
    "Condition",
    "ExpertEncoder",
    "HMEFConfig",
    "HMEFFeatures",
    "HMEFPlanner",
    "InputDims",
    "JointBlock",
    "PerceiverCompressor",
    "StepOutput",
    "clear_feature_memo",
    "compute_features",
    "compute_features_for",
    "concat_features",
    "ego_from_batch",
    "frozen_key",
    "frozen_parents",
    "full",
    "input_dims",
    "load_hmef",
    "load_planner",
    "scene_key",
    "scene_noise",
    "step_assignment",
    "time_grid",
    "tiny",
    "timestep_embedding",
]
