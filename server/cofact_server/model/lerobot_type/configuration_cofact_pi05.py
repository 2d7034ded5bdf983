"""The `cofact_pi05` policy type's config: lerobot's pi0.5 config with the CofactVLA defaults (paper, table 5), optional
model dimensions, a local tokenizer and CofactVLA's training options (CCR in the training forward, language dropout).

lerobot's layout of a policy type, which its factories look up by name: this module registers the type
(`PreTrainedConfig.register_subclass`); the policy is `CofactPI05Policy` in the sibling `modeling_cofact_pi05`, the
processors `make_cofact_pi05_pre_post_processors` in `processor_cofact_pi05`; this module imports neither of them.
The CCR settings it declares are `method.ccr.CCRSettings`; the loader hands them to the engine.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Literal

from lerobot.configs import PreTrainedConfig
from lerobot.policies.pi05.configuration_pi05 import PI05Config

from cofact_client.vocabulary import DEFAULT_BETA, INTERVENTIONS, UnknownIntervention, intervention_params
from cofact_server.model.lerobot_type.state_tokens import STATE_TOKEN_INITS
from cofact_server.model.method.ccr import CCRSettings, default_ccr_layers, default_ccr_top_k
from cofact_server.model.params import CofactParams

GEMMA_FIELDS = ("width", "depth", "mlp_dim", "num_heads", "num_kv_heads", "head_dim")
VISION_FIELDS = ("hidden_size", "num_hidden_layers", "num_attention_heads", "intermediate_size", "patch_size")
# The interventions by name (cofact_client.vocabulary: none, ccr, opg, opg+ccr, cfg, add, sub): a Literal, so lerobot's
# command line refuses an unknown --policy.cofact_mode as argparse does (its usage, one error line naming the choices,
# exit 2).
CofactMode = Literal[INTERVENTIONS]


@dataclass
class ModelDimensions:
    """Sizes that lerobot's pi0.5 hard-codes. `vlm`/`expert` take GEMMA_FIELDS, `vision` VISION_FIELDS."""

    vlm: dict[str, int]
    expert: dict[str, int]
    vision: dict[str, int]
    vocab_size: int

    def __post_init__(self) -> None:
        for name, part, fields in (("vlm", self.vlm, GEMMA_FIELDS), ("expert", self.expert, GEMMA_FIELDS),
                                   ("vision", self.vision, VISION_FIELDS)):
            if set(part) != set(fields):
                raise ValueError(f"model_dimensions.{name} needs exactly {fields}, got {sorted(part)}")
        if self.vlm["depth"] != self.expert["depth"]:
            raise ValueError("model_dimensions: the backbone and the action expert must have the same depth")
        for key in ("num_kv_heads", "head_dim"):
            if self.vlm[key] != self.expert[key]:
                raise ValueError(f"model_dimensions: the expert attends to the backbone's cache, so {key} must match")
        # lerobot 0.6.1 reshapes attention outputs as 1 * 8 * head_dim in its joint forward.
        if self.vlm["num_heads"] != 8 or self.expert["num_heads"] != 8:
            raise ValueError("model_dimensions: lerobot's pi0.5 assumes num_heads = 8")


@PreTrainedConfig.register_subclass("cofact_pi05")
@dataclass
class CofactPI05Config(PI05Config):
    """pi0.5 plus the CofactVLA defaults (paper, table 5) and optional model dimensions."""

    model_dimensions: dict[str, Any] | None = None
    # The intervention of lerobot's own loops (lerobot-eval, -record, the async server): a name pins its server mode,
    # gamma and beta (cofact_client.vocabulary.PRESETS). cofact_gamma and cofact_beta are strengths: None is the
    # name's own; a number sets the strength of a part the name turns on, and never turns on a part it leaves off,
    # because a checkpoint's saved values and the command line's are merged before the config sees them (so none is
    # plain pi0.5 and opg has no CCR, whatever a checkpoint saved). cofact_beta is also the training forward's CCR
    # strength (train_ccr), None meaning the paper's 0.15.
    cofact_mode: CofactMode = "opg+ccr"
    cofact_gamma: float | None = None
    cofact_beta: float | None = None
    # Backbone layers whose K/V CCR cleans; None = the paper's 15 and 16 of 18 at the same relative depth
    # (ccr.default_ccr_layers: only the last layer of a 4-layer backbone).
    ccr_layers: list[int] | None = None
    # Most bias directions CCR removes per K/V head; None = the paper's 16 of 256 as a share of head_dim.
    ccr_top_k: int | None = None
    # A direction is a bias direction when its eigenvalue exceeds ccr_eps * max|lambda| ("relative", the default:
    # scale-free, so one value holds for every layer, K and V alike) or ccr_eps itself ("absolute", the paper's
    # lambda > epsilon, whose value the paper does not give and whose units are those of the K/V variance).
    ccr_eps: float = 1e-3
    ccr_eps_mode: str = "relative"
    # "forward" (the paper's text): cleaned inside the backbone pass, before each chosen layer's attention;
    # "cache": cleaned on the KV cache after the pass (ccr.PLACEMENTS).
    ccr_placement: str = "forward"
    ccr_solver: str = "eigh"
    # Observation keys of the openpi wire format -> this checkpoint's input features.
    wire_keys: dict[str, str] = field(default_factory=dict)
    # A local tokenizer directory (None: the offline word-level one for small dimensions, else PaliGemma's).
    tokenizer_path: str | None = None
    # Training: CCR at ccr_layers with strength cofact_beta in the training forward, so the action expert
    # learns on the cleaned K/V it sees at inference.
    train_ccr: bool = True
    # Training: P(a sample's task tokens are masked out of attention), so the counterfactual (task-masked)
    # branch is trained in distribution rather than extrapolated.
    language_dropout: float = 0.1
    # Training: P(a sample's cameras are all masked out of attention), so the policy learns to act from its state
    # and instruction too rather than from the images alone (0: every sample sees its cameras, as lerobot's pi0.5).
    camera_dropout: float = 0.0
    # A model built from scratch: "ordinal" starts the state's bin-number tokens ordered (state_tokens.py), "random"
    # as every other token. Only the offline word-level tokenizer's (model_dimensions set); a save's weights
    # replace either when it is loaded.
    state_token_init: str = "random"

    def __post_init__(self):
        super().__post_init__()
        if not 0.0 <= self.language_dropout <= 1.0:
            raise ValueError(f"language_dropout must be in [0, 1], got {self.language_dropout}")
        if not 0.0 <= self.camera_dropout < 1.0:
            raise ValueError(f"camera_dropout must be in [0, 1), got {self.camera_dropout}")
        if self.state_token_init not in STATE_TOKEN_INITS:
            raise ValueError(f"state_token_init must be one of {', '.join(STATE_TOKEN_INITS)}, "
                             f"got {self.state_token_init!r}")
        if self.state_token_init != "random" and (self.model_dimensions is None or self.tokenizer_path):
            raise ValueError("state_token_init 'ordinal' is for a small model with the word-level tokenizer "
                             "(model_dimensions set, no tokenizer_path)")
        try:  # names a bad mode, gamma or beta when the config is made (a strength the mode does not use too)
            self.cofact_params()
            CofactParams("opg", 0.0 if self.cofact_gamma is None else self.cofact_gamma, self.ccr_strength)
        except UnknownIntervention as exc:
            raise ValueError(f"cofact_mode: {exc}") from None
        except ValueError as exc:
            raise ValueError(str(exc).replace("cofact.", "cofact_")) from None
        # names a bad CCR field when the config is made (the layers are checked against the depth later)
        CCRSettings((), 1 if self.ccr_top_k is None else self.ccr_top_k, self.ccr_eps, self.ccr_eps_mode,
                    self.ccr_placement, self.ccr_solver)

    def cofact_params(self) -> CofactParams:
        """What lerobot's loops apply: the named intervention at the configured strengths (None: the name's own)."""
        return CofactParams(**intervention_params(self.cofact_mode, self.cofact_gamma, self.cofact_beta))

    @property
    def ccr_strength(self) -> float:
        """The training forward's CCR strength (train_ccr): cofact_beta, or the paper's 0.15."""
        return DEFAULT_BETA if self.cofact_beta is None else float(self.cofact_beta)

    def dimensions(self) -> ModelDimensions | None:
        return None if self.model_dimensions is None else ModelDimensions(**self.model_dimensions)

    def ccr_settings(self, depth: int, head_dim: int) -> CCRSettings:
        layers = tuple(self.ccr_layers) if self.ccr_layers else default_ccr_layers(depth)
        top_k = self.ccr_top_k if self.ccr_top_k is not None else default_ccr_top_k(head_dim)
        return CCRSettings(layers, top_k, self.ccr_eps, self.ccr_eps_mode, self.ccr_placement,
                           self.ccr_solver).check_depth(depth)
