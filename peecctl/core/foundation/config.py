"""Typed configuration: one tree of dataclasses whose defaults are SPEC's values, and nowhere else.

A config is built from the defaults, then a TOML file (``--config FILE``), then ``--set
section.key=value`` overrides, in that order. Every field carries its allowed range, so a
bad value is refused with the key and the range named, and an unknown key with the valid
keys of its section.

Ranges of per-episode parameters (``game.speed_ratio``, ``game.shooting_radius``) are pairs
``[low, high]`` drawn uniformly per episode; a single number pins the parameter (low = high).
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import math
import re
import sys
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, get_type_hints

if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover
    import tomli as tomllib

from peecctl.core.foundation.errors import ConfigError

Range = tuple[float, float]
Names = tuple[str, ...]  # a list of names, each one of the field's choices or matching its pattern (TOML array or "a,b")

#: The nonlinearities a PPO learner's networks may use (``ppo.activation``; peecctl/core/learning/agents/networks.py).
ACTIVATION_NAMES = ("relu", "tanh")
#: The derived features a player's internal state may carry (SPEC section 3; peecctl/core/simulation/features.py).
DERIVED_FEATURE_NAMES = ("bearing", "distance", "shot_probability", "opponent_heading", "wall_ahead", "evader_reach")
#: Each player's default derived features (the learning study, docs/recipe.md); AgentConfig's own default is none.
PURSUER_FEATURES = ("bearing", "distance", "shot_probability", "wall_ahead")
EVADER_FEATURES = ("bearing", "distance", "wall_ahead")
#: The reference evaders a learner may train against (SPEC 4b; peecctl/core/simulation/reference.py).
TRAINING_REFERENCE_EVADERS = ("flee", "random-steering")
#: A stored run's player as an opponent or a starting point: ``run:REF`` or ``run:REF@EPISODE`` (REF a run
#: id, id prefix or name; EPISODE the training episodes of one of its policy checkpoints, default its latest).
STORED_PLAYER = r"run:[A-Za-z0-9][A-Za-z0-9_.-]*(@\d+)?"
_STORED_HINT = "run:REF[@EPISODE] (a stored run's player at its checkpoint of EPISODE training episodes, default the latest)"

KNOT = 1852.0 / 3600.0  # m/s
#: The paper's learning rate (SPEC section 4): every optimiser's unless a learner's own ``lr`` says otherwise.
LEARNING_RATE = 3e-4


def _field(default: Any, doc: str, *, gt=None, ge=None, le=None, lt=None, choices=None, pattern=None,
           min_items=0):
    """A config field with its documentation and allowed range (``pattern``: a regular expression
    a string, or each name of a list, must match whole, given as (regex, how to describe it);
    ``min_items``: the fewest names a list may hold)."""
    meta = {"doc": doc, "gt": gt, "ge": ge, "le": le, "lt": lt, "choices": choices, "pattern": pattern,
            "min_items": min_items}
    if isinstance(default, (list, dict)) or dataclasses.is_dataclass(default):
        return field(default_factory=lambda: default, metadata=meta)
    return field(default=default, metadata=meta)


def _section(cls, doc: str):
    return field(default_factory=cls, metadata={"doc": doc})


@dataclass
class GameConfig:
    """The PEEC game (SPEC section 1)."""

    width: float = _field(1000.0, "map width W (m)", gt=0)
    height: float = _field(1000.0, "map height H (m)", gt=0)
    dt: float = _field(1.0, "time step (s)", gt=0)
    horizon: float = _field(1000.0, "maximum mission time T (s); T/dt steps at most", gt=0)
    reference_speed: float = _field(15 * KNOT, "v_ref = pursuer speed v_p (m/s), 15 kn", gt=0)
    speed_ratio: Range = _field((0.1, 4.0), "rho = v_e/v_p, drawn U(low, high) per episode", gt=0)
    lateral_acceleration: float = _field(0.9 * math.pi, "bound U on |u| (m/s^2), both players", gt=0)
    capture_radius: float = _field(25.0, "r_c (m)", gt=0)
    shooting_radius: Range = _field((25.0, 100.0), "r_sh (m), drawn U(low, high) per episode", gt=0)
    min_initial_distance: float = _field(100.0, "initial positions resampled until this far apart (m)", ge=0)

    @property
    def max_steps(self) -> int:
        """T/dt, the number of steps after which an episode times out."""
        return max(1, int(round(self.horizon / self.dt)))


@dataclass
class RewardConfig:
    """Per-step reward coefficients and terminal rewards (SPEC section 2)."""

    time: float = _field(0.5, "alpha_T: time penalty per second (pursuer -, evader +)", ge=0)
    query: float = _field(0.0, "alpha_Q: pursuer's penalty per query")
    boundary: float = _field(10.0, "alpha_B: penalty per step on which a player is clipped at the map edge", ge=0)
    acceleration: float = _field(0.5, "alpha_A: penalty per unit steering cost |u|/U", ge=0)
    capture: float = _field(1000.0, "terminal reward of the pursuer on capture (the evader gets minus this)", ge=0)
    shot: float = _field(100.0, "terminal penalty of the pursuer when shot", ge=0)


@dataclass
class TD3Config:
    """TD3 navigation learner (paper Table, SPEC section 4); the rest chosen in docs/learners.md."""

    tau: float = _field(0.005, "soft target update rate", gt=0, le=1)
    policy_noise: float = _field(0.2, "target policy smoothing noise std", ge=0)
    noise_clip: float = _field(0.5, "target policy smoothing noise clip", ge=0)
    policy_delay: int = _field(5, "critic updates per actor and target update", ge=1)
    exploration_noise: float = _field(0.1, "Gaussian action noise std while acting", ge=0)
    sequence_length: int = _field(
        32, "trained steps per replayed sequence (each sequence lies inside one episode)", ge=1
    )
    burn_in: int = _field(
        16,
        "steps of history replayed before the trained steps only to build the LSTM state from zeros "
        "(fewer at an episode start, none with memory = none)",
        ge=0,
    )
    warmup_steps: int = _field(
        25_000, "transitions (all lanes together) acted with the warm-up steering (td3.warmup) before the first update",
        ge=0,
    )
    warmup: str = _field(
        "reference",
        "steering during the warm-up: uniform (a ~ U(-1, 1), the paper's TD3) or reference (the reference player's "
        "steering plus Gaussian td3.warmup_noise: the pursuer steers as the scripted pursuer, the evader as flee, so "
        "the replay holds captures and escapes from the start)",
        choices=("uniform", "reference"),
    )
    warmup_noise: float = _field(0.2, "std of the Gaussian noise on the reference warm-up steering", ge=0)
    imitation: float = _field(
        0.0,
        "weight of a behaviour-cloning term in the actor loss, which becomes -Q / mean|Q| + imitation * "
        "mean((a - a_ref)^2), a_ref the reference player's steering (td3.warmup's) on the replayed observations "
        "(TD3+BC, Fujimoto & Gu 2021); 0: the paper's TD3, -Q (docs/recipe.md)",
        ge=0,
    )
    update_every: int = _field(
        512, "transitions added to the replay (all lanes together) per TD3 update (critic step)", ge=1
    )
    preactivation_penalty: float = _field(
        1.0,
        "weight of the actor-loss penalty mean(max(0, |pre-tanh output| - 2.5)^2): zero while |a| < 0.987, it "
        "keeps tanh out of saturation, where its gradient vanishes and the policy freezes at full steering "
        "(docs/learners.md)",
        ge=0,
    )


@dataclass
class PPOConfig:
    """PPO query-decision learner (pursuer only); the rest chosen in docs/learners.md."""

    lr: float = _field(
        LEARNING_RATE,
        "learning rate of the PPO optimiser (SHADOW's query policy and its value network; MultiHead PPO's actor and "
        "critic); the player's other learners use agents.<player>.lr",
        gt=0,
    )
    clip: float = _field(0.2, "policy ratio clip epsilon", gt=0, lt=1)
    gae_lambda: float = _field(0.95, "lambda of generalised advantage estimation", ge=0, le=1)
    rollout_steps: int = _field(128, "steps per lane collected between two PPO updates", ge=1)
    epochs: int = _field(2, "passes over one rollout per update", ge=1)
    minibatches: int = _field(4, "minibatches per pass; each is a set of whole episode sequences", ge=1)
    entropy_coef: float = _field(0.01, "weight of the Bernoulli entropy bonus", ge=0)
    value_coef: float = _field(0.5, "weight of the value loss", ge=0)
    max_grad_norm: float = _field(0.5, "gradient norm clip, per network (policy, value)", gt=0)
    target_kl: float = _field(
        0.0,
        "early stop of one PPO update: the first minibatch whose approx_kl (of the policy before its step against the "
        "rollout's) exceeds 1.5 x target_kl is not applied and the update ends there, as SB3's target_kl; the number "
        "of optimiser steps taken is the update's 'steps' row (0: off, every epoch and minibatch; docs/recipe.md)",
        ge=0,
    )
    activation: str = _field(
        "relu",
        "nonlinearity between the two linear layers after the memory in the PPO policy and value networks (SHADOW's "
        "query policy, MultiHead PPO): relu (the other learners' too) or tanh (SB3's and CleanRL's PPO default; a "
        "ReLU layer whose every unit died leaves a constant P(q = 1), docs/recipe.md)",
        choices=ACTIVATION_NAMES,
    )
    initial_query_probability: float = _field(
        0.05,
        "P(q = 1) the query policy starts at in every state (SHADOW's PPO, MultiHead PPO's query head; P-DQN and "
        "HyAR draw their random discrete actions with it): the output layer's bias is set to logit(p) and its "
        "weights scaled by 0.01. 0 keeps PyTorch's default initialisation (P near 0.5, as the paper)",
        ge=0, lt=1,
    )
    imitation: float = _field(
        0.0,
        "weight of a distillation term in the PPO loss, imitation * BCE(P(q = 1), q_ref), q_ref the reference query "
        "rule [t - t0 >= ppo.imitation_period] (ask once the last observation is that many steps old, as the "
        "scripted pursuer does) on the rollout's observations (kickstarting, Schmitt et al. 2018); 0: the paper's "
        "PPO (docs/recipe.md)",
        ge=0,
    )
    imitation_period: int = _field(
        100, "steps since the last observation after which the reference query rule of ppo.imitation asks", ge=1
    )
    imitation_balance: bool = _field(
        False,
        "weigh the reference rule's 'ask' and 'wait' targets equally in ppo.imitation (the mean of the BCE over each "
        "class; class-balanced BCE): a policy that cannot yet tell an old observation from a fresh one then sits "
        "near P(q = 1) = 0.5, not at the rare 'ask' targets' rate (false: every step weighs the same)",
    )


@dataclass
class OpponentModelConfig:
    """The opponent model: estimate of the opponent's current position and sigma (SPEC section 4)."""

    enabled: bool = _field(True, "use the opponent model's estimate (off: last observed position, sigma 0)")
    supervision: str = _field(
        "observed",
        "train on the true position only when observed (the paper) or on every step (privileged)",
        choices=("observed", "privileged"),
    )
    sequence_length: int = _field(64, "steps per lane collected between two opponent-model updates", ge=1)
    epochs: int = _field(1, "passes over the collected steps per update", ge=1)
    minibatches: int = _field(8, "minibatches per pass; each is a set of whole episode sequences", ge=1)
    eps: float = _field(1.0, "epsilon of the loss ||s_e - s_e'|| / (2 sigma + eps) + 0.5 log(sigma + eps), in metres", gt=0)
    max_grad_norm: float = _field(1.0, "gradient norm clip", gt=0)


@dataclass
class MultiHeadPPOConfig:
    """MultiHead PPO baseline (pursuer): one recurrent actor, a Bernoulli query head and a
    tanh-squashed Gaussian steering head, one critic. PPO's shared values (clip, GAE lambda,
    rollout, epochs, minibatches, coefficients) are ``agents.<player>.ppo``'s."""

    ratio: str = _field(
        "joint",
        "how the heads' log-probabilities enter PPO's ratio: joint (log p(q) + log p(u), one clipped loss) "
        "or separate (one clipped loss per head, summed)",
        choices=("joint", "separate"),
    )
    log_std_init: float = _field(-0.5, "initial log standard deviation of the steering head (state-independent)")


@dataclass
class PDQNConfig:
    """P-DQN baseline (pursuer): Q(history, k, u_k) over k in {no query, query}, each with a
    steering parameter u_k in [-1, 1]. Replay, sequences, warm-up, update schedule and target
    rate are ``agents.<player>.td3``'s."""

    epsilon_start: float = _field(1.0, "epsilon-greedy probability of a random discrete action at the start", ge=0, le=1)
    epsilon_end: float = _field(0.05, "epsilon after the decay", ge=0, le=1)
    epsilon_decay_steps: int = _field(200_000, "transitions (all lanes) over which epsilon falls linearly", ge=1)
    parameter_noise: float = _field(0.1, "Gaussian noise std on the steering parameters while exploring", ge=0)


@dataclass
class HyARConfig:
    """HyAR baseline (pursuer): an embedding per discrete action and a conditional VAE whose
    latent encodes the steering parameter; TD3 acts in the latent space. Replay, sequences,
    warm-up and update schedule are ``agents.<player>.td3``'s."""

    embedding_dim: int = _field(4, "width of the discrete-action embedding table", ge=1)
    latent_dim: int = _field(4, "width of the VAE latent that encodes the steering parameter", ge=1)
    vae_hidden_dim: int = _field(64, "hidden width of the VAE's encoder and decoder", ge=1)
    vae_pretrain_updates: int = _field(2_000, "VAE updates on the warm-up experience before TD3 starts", ge=0)
    vae_update_every: int = _field(10, "TD3 updates per VAE update after the pre-training", ge=1)
    vae_batch_size: int = _field(64, "transitions per VAE update (HyAR's code: 64)", ge=1)
    kl_weight: float = _field(
        0.25, "weight of the VAE's KL term (mean over latent dimensions), relative to the steering "
        "reconstruction MSE (HyAR's code: 2 MSE + 1 dynamics + 0.5 KL, here divided by 2)", ge=0)
    dynamics_weight: float = _field(
        0.5, "weight of the VAE's next-state prediction term (HyAR's dynamics predictive loss), relative to "
        "the steering reconstruction MSE", ge=0)
    latent_range: float = _field(
        96.0, "latent space constraint: the central percentage of encoded latents, per dimension, the actor's "
        "z in [-1, 1] is mapped onto (96: the 2nd to the 98th percentile, as HyAR's code)", gt=0, le=100)
    latent_range_batch: int = _field(
        5_000, "transitions encoded to measure the latent range after every VAE update (HyAR's code: 5000)", ge=2)


@dataclass
class AgentConfig:
    """One player's learners. The evader has no query module, so it ignores ``ppo``."""

    memory: str = _field(
        "lstm",
        "recurrent memory of every network of this player (TD3, PPO, opponent model): lstm, "
        "or none (a feed-forward layer of equal width)",
        choices=("lstm", "none"),
    )
    features: Names = _field(
        (),
        "derived features appended to this player's internal state, functions of its other fields only "
        "(SPEC section 3; docs/recipe.md): bearing (cos, sin of the estimate in the player's frame), distance "
        "(to the estimate / W), shot_probability (2^(-d/r_sh) at that distance), opponent_heading (cos, sin of the "
        "last observed opponent heading relative to the player's), wall_ahead (distance to the map edge along the "
        "heading / W); [] for none",
        choices=DERIVED_FEATURE_NAMES,
    )
    hidden_dim: int = _field(256, "hidden width of every network", ge=1)
    lr: float = _field(LEARNING_RATE, "learning rate of every optimiser but PPO's (ppo.lr)", gt=0)
    gamma: float = _field(0.99, "discount factor", gt=0, le=1)
    batch_size: int = _field(32, "minibatch size (sequences)", ge=1)
    replay_size: int = _field(1_000_000, "replay buffer capacity (transitions)", ge=1)
    reward_scale: float = _field(
        0.01, "rewards are multiplied by this inside the learners (capture 1000 -> a target of 10)", gt=0
    )
    distance_shaping: float = _field(
        0.0,
        "weight k of the potential-based shaping gamma*Phi(s') - Phi(s), Phi = -k d/W for the pursuer, +k d/W "
        "for the evader, added to the reward this player's learners see (never to payoffs or metrics; "
        "0: SPEC's rewards only; peecctl/core/learning/shaping.py)",
        ge=0,
    )
    information_shaping: float = _field(
        0.0,
        "weight c of the potential-based shaping gamma*Phi(s') - Phi(s), Phi = -c e/W with e the distance between the "
        "opponent position this player's internal state holds and the true one, added to the reward its learners see "
        "(a survived query pays at once; never in payoffs or metrics; 0: off; peecctl/core/learning/shaping.py)",
        ge=0,
    )
    shot_penalty: float = _field(
        0.0,
        "extra cost the pursuer's learners see when it is shot, on top of SPEC's -100 (the evader is never shot and "
        "ignores it). SPEC's -100 is less than a timeout costs (-0.5 a step, up to 1,000 steps, plus steering), so a "
        "payoff-maximising pursuer that cannot capture prefers being shot; never in payoffs or metrics; 0: SPEC's "
        "reward (docs/recipe.md)",
        ge=0,
    )
    amp: str = _field(
        "auto",
        "autocast precision of the gradient updates: auto (bf16 where this machine runs bf16 LSTMs: AVX-512/AMX "
        "CPUs, bf16 GPUs; fp32 elsewhere, e.g. AVX2-only CPUs), bf16 (refused where it cannot run) or off (fp32); "
        "acting in training episodes is always fp32 (validation plays in evaluation.amp)",
        choices=("auto", "bf16", "off"),
    )
    td3: TD3Config = _section(TD3Config, "TD3 navigation")
    ppo: PPOConfig = _section(PPOConfig, "PPO query decision (pursuer only)")
    opponent_model: OpponentModelConfig = _section(OpponentModelConfig, "opponent model")
    mhppo: MultiHeadPPOConfig = _section(MultiHeadPPOConfig, "MultiHead PPO baseline (pursuer, method mhppo)")
    pdqn: PDQNConfig = _section(PDQNConfig, "P-DQN baseline (pursuer, method pdqn)")
    hyar: HyARConfig = _section(HyARConfig, "HyAR baseline (pursuer, method hyar)")


@dataclass
class AgentsConfig:
    """Both players' learners."""

    pursuer: AgentConfig = _section(lambda: AgentConfig(features=PURSUER_FEATURES, td3=TD3Config(imitation=0.4),
                                                        shot_penalty=400.0),
                                    "the pursuer")
    evader: AgentConfig = _section(lambda: AgentConfig(features=EVADER_FEATURES, distance_shaping=300.0),
                                   "the evader")


@dataclass
class OpponentsConfig:
    """Whom each learner meets during co-training (SPEC section 4 leaves it open; the paper: always
    the co-trained opponent). Lanes are assigned at each episode start; docs/recipe.md."""

    reference_episodes: int = _field(
        0,
        "training episodes at the start in which the learners meet reference players only: half the lanes the "
        "learned pursuer against opponents.reference_evader, half opponents.reference_pursuer against the learned "
        "evader (0: co-trained from the start, the paper)", ge=0)
    reference_fraction: float = _field(
        1.0, "after those episodes, the share of lanes in which a learner meets a reference player (half for "
             "each learner); the rest co-train (1: the learners never meet each other while training, the measured "
             "default; 0: co-trained, the paper; docs/recipe.md)", ge=0, le=1)
    reference_pursuer: Names = _field(
        ("scripted-k40",),
        "the reference pursuers the learned evader meets; several (scripted-k0,scripted-k40) take its reference "
        "lanes in turn, lane by lane",
        min_items=1, pattern=(rf"scripted-k\d+|{STORED_PLAYER}",
                              f"scripted-kK with K >= 0 (the scripted pursuer that queries every K steps) or {_STORED_HINT}"))
    reference_evader: Names = _field(
        ("random-steering",),
        "the reference evaders the learned pursuer meets; several take its reference lanes in turn, lane by lane",
        min_items=1, pattern=("|".join([*TRAINING_REFERENCE_EVADERS, STORED_PLAYER]),
                              f"{', '.join(TRAINING_REFERENCE_EVADERS)} or {_STORED_HINT}"))
    past_fraction: float = _field(
        0.0, "share of lanes in which a learner meets a past checkpoint of its opponent (half for each learner), "
             "drawn from the last opponents.past_pool validation checkpoints, redrawn at every validation", ge=0, le=1)
    past_pool: int = _field(4, "how many of the latest validation checkpoints the past opponents are drawn from", ge=1)
    past_weighting: str = _field(
        "uniform", "how each learner's past opponent is drawn from the pool at every validation: uniform, or pfsp "
                   "(prioritised fictitious self-play, 'hardest first': weight (1 - x)^2, x the learner's win rate "
                   "against that checkpoint in its past lanes so far, (wins + 1) / (games + 2); docs/recipe.md)",
        choices=("uniform", "pfsp"))
    learner: str = _field(
        "both", "which players learn: both, or only the pursuer (every lane against opponents.reference_evader) or "
                "the evader (every lane against opponents.reference_pursuer), e.g. a best response to a frozen "
                "player (peecctl exploit); validation then plays the learner against the first of those",
        choices=("both", "pursuer", "evader"))


@dataclass
class TrainingConfig:
    """The co-training protocol (SPEC section 4)."""

    episodes: int = _field(20_000, "training episodes", ge=1)
    seed: int = _field(0, "seed of the training episodes and of every learner", ge=0)
    validate_every: int = _field(
        500, "validation (and a policy checkpoint) every this many training episodes; SPEC's 250 in --profile paper and "
             "--profile quick (a 20,000-episode run validated every 250 spends a quarter of its time there: "
             "docs/performance.md)", ge=1)
    validation_episodes: int = _field(50, "episodes of one validation (fixed seeds, deterministic policies)", ge=1)
    validation_reference_episodes: int = _field(
        25, "at every validation, also play each learner this many episodes (the first of the validation seeds) against "
            "each of training.validation_reference_pursuer / _evader: curves reference/..., and the score "
            "--checkpoint best ranks (0: off, validation plays the co-trained pair only; docs/training.md)", ge=0)
    validation_reference_pursuer: Names = _field(
        ("scripted-k0", "scripted-k40"), "the scripted pursuers the learned evader validates against "
                                         "(training.validation_reference_episodes)",
        min_items=1, pattern=(r"scripted-k\d+", "scripted-kK with K >= 0"))
    validation_reference_evader: Names = _field(
        TRAINING_REFERENCE_EVADERS, "the scripted evaders the learned pursuer validates against",
        min_items=1, pattern=("|".join(TRAINING_REFERENCE_EVADERS), ", ".join(TRAINING_REFERENCE_EVADERS)))
    policy_average: int = _field(
        5, "the policy each validation plays and each checkpoint stores (what eval, the panel and the past "
           "opponents meet): the mean of the learners' acting weights at the last this many validations, "
           "stochastic weight averaging over checkpoints; the learners go on from their own weights "
           "(1: the current weights; 5 measured on 5 seeds, docs/recipe.md)", ge=1)
    best_window: int = _field(
        4, "--checkpoint best: the checkpoint that ends the run of this many consecutive validations with the highest "
           "mean score (reference/score where the run validates against reference players, else validation/P_win); "
           "1: the single highest validation", ge=1)
    parallel_episodes: int = _field(256, "training episodes played at once (lanes of the batched game); the TD3 and PPO schedules in docs/learners.md assume 256", ge=1)
    max_loss: float = _field(1e6, "a loss above this (or NaN) stops the run as FAILED, naming the network", gt=0)
    torch_threads: int = _field(0, "torch CPU threads (0: this job's share of the cores beside the other peecctl jobs of the host, all of them when alone; docs/performance.md)", ge=0)
    parallel_updates: bool = _field(
        True,
        "on a CPU job with 2 or more torch threads, run the pursuer's and the evader's updates, and their acting and "
        "opponent-model estimates (training steps and validation), at once in two threads, each with half the torch "
        "threads, and a PPO update's policy and value halves at once (they share nothing: the same numbers; "
        "docs/performance.md); false: one after the other with all threads")
    curriculum_episodes: int = _field(
        0, "speed-ratio curriculum: over this many training episodes the upper bound of rho rises linearly from "
           "training.curriculum_speed_ratio to game.speed_ratio's (0: no curriculum)", ge=0)
    curriculum_speed_ratio: float = _field(
        1.0, "the upper bound of rho at the start of the curriculum (clipped into game.speed_ratio)", gt=0)
    opponents: OpponentsConfig = _section(OpponentsConfig, "whom the learners meet during training")
    init_pursuer: str = _field(
        "", "start the pursuer from a stored run's pursuer (its acting networks; same method and sizes): "
            f"{_STORED_HINT}; empty: freshly initialised", pattern=(f"|{STORED_PLAYER}", f"empty or {_STORED_HINT}"))
    init_evader: str = _field(
        "", "start the evader from a stored run's evader, as training.init_pursuer",
        pattern=(f"|{STORED_PLAYER}", f"empty or {_STORED_HINT}"))


@dataclass
class EvaluationConfig:
    """The held-out evaluation (SPEC section 6)."""

    episodes: int = _field(500, "held-out evaluation episodes", ge=1)
    seed: int = _field(
        20_240_601,
        "the one fixed evaluation seed; its episode seeds come from a stream training never draws from",
        ge=0,
    )
    amp: str = _field(
        "auto",
        "precision of the networks while evaluating and validating: auto (bf16 autocast where this machine runs bf16 "
        "LSTMs, 1.3-1.6x faster on AVX-512 and AMX CPUs; fp32 elsewhere), bf16 (refused where it cannot run) or off "
        "(fp32 everywhere, as training episodes act; the evaluation set id then says +evaluation.amp=off)",
        choices=("auto", "bf16", "off"),
    )
    query: str = _field(
        "greedy",
        "how a Bernoulli query policy (SHADOW's PPO, MultiHead PPO) decides while evaluating: greedy (q = 1 iff "
        "P(q = 1) > 1/2, SPEC's deterministic policies) or sampled (q ~ Bernoulli(P(q = 1)) from uniforms hashed "
        "from the observation: the policy as it trained; the set id then says +evaluation.query=sampled)",
        choices=("greedy", "sampled"),
    )


#: Every pursuer ``peecctl train`` can train (SPEC section 5); the evader is always SHADOW's.
METHOD_NAMES = ("shadow", "no-comm", "random-comm", "periodic", "mhppo", "pdqn", "hyar")


@dataclass
class MethodConfig:
    """Which pursuer is trained (the evader is always a SHADOW evader co-trained with it)."""

    name: str = _field("shadow", "the pursuer's method", choices=METHOD_NAMES)
    k: int = _field(30, "k of method periodic: the pursuer queries on steps k, 2k, 3k, ...", ge=1)


@dataclass
class PEECConfig:
    """The whole configuration tree."""

    game: GameConfig = _section(GameConfig, "the game")
    rewards: RewardConfig = _section(RewardConfig, "rewards")
    agents: AgentsConfig = _section(AgentsConfig, "learners")
    training: TrainingConfig = _section(TrainingConfig, "training")
    evaluation: EvaluationConfig = _section(EvaluationConfig, "evaluation")
    method: MethodConfig = _section(MethodConfig, "the pursuer's method")


# ---------------------------------------------------------------------------------------------
# Building, validating and printing configs


def _hints(cls) -> dict[str, Any]:
    return get_type_hints(cls)


def _describe_range(meta: dict) -> str:
    if meta.get("pattern"):
        return meta["pattern"][1]
    if meta.get("choices"):
        return "one of " + ", ".join(meta["choices"])
    parts = []
    for key, sym in (("gt", ">"), ("ge", ">="), ("lt", "<"), ("le", "<=")):
        if meta.get(key) is not None:
            parts.append(f"{sym} {meta[key]:g}")
    return " and ".join(parts) if parts else "any value"


def _check_bounds(key: str, value: float, meta: dict) -> None:
    bad = (
        (meta.get("gt") is not None and not value > meta["gt"])
        or (meta.get("ge") is not None and not value >= meta["ge"])
        or (meta.get("lt") is not None and not value < meta["lt"])
        or (meta.get("le") is not None and not value <= meta["le"])
        or (isinstance(value, float) and not math.isfinite(value))
    )
    if bad:
        raise ConfigError(f"{key} = {value!r} is out of range: allowed {_describe_range(meta)}")


def _coerce(key: str, value: Any, tp: Any, meta: dict) -> Any:
    """Turn a TOML/CLI value into the field's type, or raise a ConfigError naming the key."""
    if tp is bool:
        if not isinstance(value, bool):
            raise ConfigError(f"{key} = {value!r} must be true or false")
        return value
    if tp is int:
        if isinstance(value, bool) or not isinstance(value, int):
            if isinstance(value, float) and value.is_integer():
                value = int(value)
            else:
                raise ConfigError(f"{key} = {value!r} must be an integer ({_describe_range(meta)})")
        _check_bounds(key, value, meta)
        return value
    if tp is float:
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise ConfigError(f"{key} = {value!r} must be a number ({_describe_range(meta)})")
        value = float(value)
        _check_bounds(key, value, meta)
        return value
    if tp is str:
        if not isinstance(value, str):
            raise ConfigError(f"{key} = {value!r} must be a string ({_describe_range(meta)})")
        if meta.get("choices") and value not in meta["choices"]:
            raise ConfigError(f"{key} = {value!r} is not allowed: {_describe_range(meta)}")
        if meta.get("pattern") and not re.fullmatch(meta["pattern"][0], value):
            raise ConfigError(f"{key} = {value!r} is not allowed: {_describe_range(meta)}")
        return value
    if tp == Names:
        items = [v.strip() for v in value.split(",") if v.strip()] if isinstance(value, str) else value
        if not isinstance(items, (list, tuple)) or not all(isinstance(v, str) for v in items):
            raise ConfigError(f"{key} = {value!r} must be a list of names ({_describe_range(meta)})")
        bad = [v for v in items if (meta.get("choices") and v not in meta["choices"])
               or (meta.get("pattern") and not re.fullmatch(meta["pattern"][0], v))]
        if bad:
            raise ConfigError(f"{key}: {bad[0]!r} is not allowed: {_describe_range(meta)}")
        if len(set(items)) != len(items):
            raise ConfigError(f"{key} = {value!r} names an item twice")
        if len(items) < meta.get("min_items", 0):
            raise ConfigError(f"{key} = {value!r} must name at least {meta['min_items']} ({_describe_range(meta)})")
        return tuple(items)
    if tp == Range:
        if isinstance(value, (int, float)) and not isinstance(value, bool):
            low = high = value
        elif isinstance(value, (list, tuple)) and len(value) == 2:
            low, high = value
        else:
            raise ConfigError(f"{key} = {value!r} must be a number (pinned) or a pair [low, high]")
        low = _coerce(f"{key}[0]", low, float, meta)
        high = _coerce(f"{key}[1]", high, float, meta)
        if low > high:
            raise ConfigError(f"{key} = [{low:g}, {high:g}] is upside down: low must be <= high")
        return (low, high)
    raise TypeError(f"unsupported config type {tp!r} for {key}")  # a programming error


def _build(cls, data: dict, prefix: str, base=None):
    """A ``cls`` from ``base`` (or the defaults) with the values of ``data`` applied."""
    obj = base if base is not None else cls()
    hints = _hints(cls)
    fields = {f.name: f for f in dataclasses.fields(cls)}
    changes = {}
    for key, value in data.items():
        full = f"{prefix}{key}"
        if key not in fields:
            section = prefix.rstrip(".") or "the top level"
            raise ConfigError(
                f"unknown key '{full}'; valid keys of {section}: {', '.join(fields)}"
            )
        tp = hints[key]
        if dataclasses.is_dataclass(tp):
            if not isinstance(value, dict):
                raise ConfigError(
                    f"'{full}' is a section; set one of its keys: "
                    + ", ".join(f"{full}.{f.name}" for f in dataclasses.fields(tp))
                )
            changes[key] = _build(tp, value, f"{full}.", getattr(obj, key))
        else:
            changes[key] = _coerce(full, value, tp, fields[key].metadata)
    return dataclasses.replace(obj, **changes)


def parse_override(text: str) -> dict:
    """``"game.dt=0.5"`` -> ``{"game": {"dt": 0.5}}``; the value is read as TOML, else as a string."""
    if "=" not in text:
        raise ConfigError(f"--set {text!r} must look like section.key=value")
    dotted, raw = text.split("=", 1)
    dotted, raw = dotted.strip(), raw.strip()
    if not dotted or any(not part for part in dotted.split(".")):
        raise ConfigError(f"--set {text!r} must look like section.key=value")
    try:
        value = tomllib.loads(f"v = {raw}")["v"]
    except tomllib.TOMLDecodeError:
        value = raw
    tree: dict = {}
    node = tree
    parts = dotted.split(".")
    for part in parts[:-1]:
        node = node.setdefault(part, {})
    node[parts[-1]] = value
    return tree


def from_dict(data: dict, base: PEECConfig | None = None) -> PEECConfig:
    """Apply a nested dict of values to ``base`` (default: SPEC's defaults)."""
    return _build(PEECConfig, data, "", base)


def load_config(path: str | Path | None = None, overrides: list[str] | tuple[str, ...] = (),
                base: PEECConfig | None = None) -> PEECConfig:
    """``base`` (default: SPEC's defaults), then the TOML file at ``path``, then each
    ``section.key=value`` override."""
    config = base if base is not None else PEECConfig()
    if path is not None:
        path = Path(path)
        try:
            data = tomllib.loads(path.read_text())
        except FileNotFoundError:
            raise ConfigError(f"config file {path} does not exist") from None
        except tomllib.TOMLDecodeError as exc:
            raise ConfigError(f"config file {path} is not valid TOML: {exc}") from None
        config = from_dict(data, config)
    for text in overrides:
        config = from_dict(parse_override(text), config)
    return config


def to_dict(config) -> dict:
    """The config as plain nested dicts (ranges as lists), ready for JSON or TOML."""
    out = {}
    for f in dataclasses.fields(config):
        value = getattr(config, f.name)
        if dataclasses.is_dataclass(value):
            out[f.name] = to_dict(value)
        elif isinstance(value, tuple):
            out[f.name] = list(value)
        else:
            out[f.name] = value
    return out


def flatten(config) -> dict[str, Any]:
    """``{"game.dt": 1.0, "agents.pursuer.td3.tau": 0.005, ...}``."""
    flat: dict[str, Any] = {}

    def walk(node: dict, prefix: str) -> None:
        for key, value in node.items():
            if isinstance(value, dict):
                walk(value, f"{prefix}{key}.")
            else:
                flat[f"{prefix}{key}"] = value

    walk(to_dict(config), "")
    return flat


def describe(config) -> list[tuple[str, Any, str]]:
    """``(dotted key, value, documentation)`` for every field, in tree order."""
    rows = []

    def walk(obj, prefix: str) -> None:
        for f in dataclasses.fields(obj):
            value = getattr(obj, f.name)
            if dataclasses.is_dataclass(value):
                walk(value, f"{prefix}{f.name}.")
            else:
                doc = f.metadata.get("doc", "")
                allowed = _describe_range(f.metadata)
                rows.append((f"{prefix}{f.name}", list(value) if isinstance(value, tuple) else value,
                             doc if allowed == "any value" else f"{doc} [{allowed}]"))

    walk(config, "")
    return rows


# ---------------------------------------------------------------------------------------------
# Stored configs across upgrades


#: The layout of the config a run stores (``runs.config_schema``). Adding a field: bump this,
#: and give the field, under the new number in ``ADDED_FIELDS``, the value that reproduces what
#: peecctl did before the field existed (``tests/test_config_schema.py`` fails until you do).
CONFIG_SCHEMA = 3


@dataclass(frozen=True)
class SameAs:
    """An added field whose earlier behaviour is another field's value (``ppo.lr`` was ``lr``)."""

    key: str


def _both_players(values: dict[str, Any]) -> dict[str, Any]:
    return {f"agents.{player}.{key}": value for key, value in values.items() for player in ("pursuer", "evader")}


#: Fields added since runs first stored configs, by the schema that added them, each with the
#: value that reproduces what peecctl did before it existed: a stored config that lacks a field
#: gets this value, never today's default (which may be another recipe). Schema 1 lists the
#: fields added from 2026-12-12 to 2026-12-20, before configs carried a schema (found in the git
#: history of this file); fields that came with the code reading them have no earlier behaviour
#: and take their default. Keep every entry: an old store may lack any of them.
ADDED_FIELDS: dict[int, dict[str, Any]] = {
    1: {
        "method.name": "shadow",
        "evaluation.amp": "off",
        "evaluation.query": "greedy",
        "training.parallel_updates": False,
        "training.curriculum_episodes": 0,
        "training.curriculum_speed_ratio": 1.0,
        "training.opponents.reference_episodes": 0,
        "training.opponents.reference_fraction": 0.0,
        "training.opponents.past_fraction": 0.0,
        "training.opponents.reference_pursuer": ["scripted-k40"],
        "training.opponents.reference_evader": ["random-steering"],
        "training.opponents.past_pool": 4,
        **_both_players({
            "features": [], "distance_shaping": 0.0, "information_shaping": 0.0, "shot_penalty": 0.0,
            "td3.preactivation_penalty": 0.0, "td3.warmup": "uniform", "td3.warmup_noise": 0.2,
            "td3.imitation": 0.0, "ppo.initial_query_probability": 0.0, "ppo.imitation": 0.0,
            "ppo.imitation_period": 100, "ppo.activation": "relu", "ppo.imitation_balance": False,
            "ppo.target_kl": 0.0,
        }),
        "agents.pursuer.ppo.lr": SameAs("agents.pursuer.lr"),
        "agents.evader.ppo.lr": SameAs("agents.evader.lr"),
    },
    2: {  # stored players as opponents and starting points (peecctl exploit)
        "training.opponents.learner": "both",
        "training.init_pursuer": "",
        "training.init_evader": "",
    },
    3: {  # the league's draw of past opponents; validation against reference players; the best window
        "training.opponents.past_weighting": "uniform",
        "training.validation_reference_episodes": 0,
        "training.validation_reference_pursuer": ["scripted-k0", "scripted-k40"],
        "training.validation_reference_evader": ["flee", "random-steering"],
        "training.best_window": 1,
        "training.policy_average": 1,
    },
}


def _get(tree: dict, dotted: str) -> Any:
    node: Any = tree
    for part in dotted.split("."):
        if not isinstance(node, dict) or part not in node:
            return _MISSING
        node = node[part]
    return node


def _set(tree: dict, dotted: str, value: Any) -> None:
    *parents, last = dotted.split(".")
    for part in parents:
        tree = tree.setdefault(part, {})
    tree[last] = value


_MISSING = object()


def from_stored(data: dict, schema: int | None) -> PEECConfig:
    """A stored run's config as the run had it: the fields it lacks (added after it was stored)
    take the value that reproduces the behaviour before them (``ADDED_FIELDS``), not today's
    defaults. ``schema``: the run's ``config_schema`` (None: stored before configs had one)."""
    if schema is not None and schema > CONFIG_SCHEMA:
        raise ConfigError(f"the run's config has schema {schema}, newer than this peecctl's {CONFIG_SCHEMA}: "
                          "upgrade peecctl to read it")
    filled = json.loads(json.dumps(data))
    for added in ADDED_FIELDS.values():
        for key, value in added.items():
            if _get(filled, key) is _MISSING:
                if isinstance(value, SameAs):
                    value = _get(filled, value.key)
                    if value is _MISSING:
                        continue  # that field is missing too: both take their default
                _set(filled, key, value)
    return from_dict(filled)


def config_hash(config) -> str:
    """A stable sha256 of the resolved config, for grouping identical runs (:func:`tree_hash`)."""
    return tree_hash(to_dict(config))


def tree_hash(tree: dict) -> str:
    """The sha256 of a config as nested dicts (``to_dict``'s form). A field added after schema 1
    that holds its earlier behaviour's value is left out, so adding a field changes the hash of
    no run that does not use it."""
    tree = json.loads(json.dumps(tree))
    for schema, added in ADDED_FIELDS.items():
        for key, value in added.items():
            if schema > 1 and not isinstance(value, SameAs) and _get(tree, key) == _plain(value):
                *parents, last = key.split(".")
                node = tree
                for part in parents:
                    node = node[part]
                del node[last]
    text = json.dumps(tree, sort_keys=True, separators=(",", ":"))
    return hashlib.sha256(text.encode()).hexdigest()


def _plain(value: Any) -> Any:
    return list(value) if isinstance(value, tuple) else value
