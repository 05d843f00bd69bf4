"""The typed configuration tree.

Every field carries the paper's value as its default (Table I of the paper, or the choice listed
in docs/model.md where the paper is silent), a one-line doc and its allowed range. Presets are data:
dictionaries of dotted overrides applied on top of the defaults; a scenario's own defaults (its
``Scenario.defaults`` in ``hodt.scenarios``) come after the preset and the user's ``--set`` last.
Invalid values fail at load time with a message naming the field and its allowed range.
"""

from __future__ import annotations

import dataclasses
import importlib.util
import math
from dataclasses import dataclass, field
from typing import Any

from hodt.errors import UserError

ALWAYS = object()  # ``neutral``: no value of the field changes a result
MAX_SEED = 2**63 - 1  # the largest seed every consumer takes (generators, HDF5's int64 attributes)


def param(default, doc: str, *, low=None, high=None, low_open=False, choices=None, neutral=None):
    """A config field with a doc string and an allowed range (checked by ``validate``).

    ``neutral``: the value at which the field changes nothing (the behavior without it), or
    ``ALWAYS``; there it is left out of ``key_dict``, so cached stages stay valid."""
    meta = {"doc": doc, "low": low, "high": high, "low_open": low_open, "choices": choices,
            "neutral": neutral}
    return field(default=default, metadata=meta)


@dataclass(frozen=True)
class TrafficConfig:
    """Poisson packet traffic and the slot structure (shared by both scenarios)."""

    arrival_rate_pps: float = param(25.0, "Poisson arrival rate per link (packets/s)", low=0.0)
    packet_bits: float = param(500e3, "packet size M (bits)", low=0.0, low_open=True)
    bandwidth_hz: float = param(10e6, "bandwidth W (Hz)", low=0.0, low_open=True)
    slot_ms: float = param(20.0, "slot duration T (ms)", low=0.0, low_open=True)
    slots: int = param(1000, "episode length (slots)", low=1)

    @property
    def slot_s(self) -> float:
        return self.slot_ms / 1e3


@dataclass(frozen=True)
class PowerConfig:
    """Joint scheduling and power allocation on a hexagonal cellular layout (paper Sec. III-A)."""

    rings: int = param(2, "hexagonal rings around the centre cell (2 -> 19 cells, 18 -> 1,027)", low=0,
                       high=18)
    cell_radius_m: float = param(500.0, "hexagon circumradius R (m)", low=0.0, low_open=True)
    min_distance_m: float = param(35.0, "minimum AP-user distance (m)", low=1.0)
    pathloss_intercept_db: float = param(128.1, "path loss at 1 km (dB)")
    pathloss_slope_db: float = param(37.6, "path loss per decade of distance (dB)", low=0.0)
    noise_dbm: float = param(-114.0, "receiver noise power sigma^2 (dBm)")
    doppler_hz: float = param(10.0, "maximum Doppler frequency f_d (Hz)", low=0.0)
    power_levels: int = param(7, "discrete actions: 0 plus (levels-1) powers", low=2)
    min_power_dbm: float = param(0.0, "smallest non-zero transmit power (dBm)")
    max_power_dbm: float = param(23.0, "largest transmit power (dBm)")
    neighbor_threshold_db: float = param(-8.0, "relative path loss a_j->i / a_i->i for a neighbor (dB)")
    max_neighbors: int = param(6, "neighbors per agent, strongest first", low=0)
    # 38.901 through Sionna, the optional extra (docs/model.md, "3GPP channels")
    channel: str = param("paper", "large-scale channel: the paper's path-loss law on the hexagonal layout "
                         "(paper), or 3GPP TR 38.901 urban macro (uma) or micro (umi) from Sionna, with "
                         "line of sight, shadowing and wraparound (extra: sionna)",
                         choices=("paper", "uma", "umi"), neutral="paper")
    inter_site_distance_m: float = param(0.0, "distance between neighbouring sites of the 38.901 channels "
                                         "(m; 0: the scenario's, UMa 500, UMi 200; the paper channel's "
                                         "geometry is cell_radius_m)", low=0.0, neutral=0.0)
    carrier_frequency_hz: float = param(2e9, "carrier frequency of the 38.901 channels (Hz)", low=5e8,
                                        high=1e11, neutral=2e9)
    indoor_probability: float = param(0.0, "share of users indoors in the 38.901 channels, with the "
                                      "low-loss outdoor-to-indoor penetration", low=0.0, high=1.0,
                                      neutral=0.0)
    traffic: TrafficConfig = field(default_factory=TrafficConfig)

    @property
    def num_links(self) -> int:
        return 1 + 3 * self.rings * (self.rings + 1)


def _beam_traffic() -> TrafficConfig:
    return TrafficConfig(arrival_rate_pps=10.0)


@dataclass(frozen=True)
class BeamConfig:
    """Coordinated beamforming in a ring of inward-facing sectors (paper Sec. III-B, IV-B)."""

    aps: int = param(6, "APs on the ring (at the vertices of a regular polygon)", low=3, high=12)
    inter_site_distance_m: float = param(200.0, "distance between adjacent APs (m)", low=1.0)
    cell_radius_m: float = param(160.0, "cell radius R (m)", low=1.0)
    sector_width_deg: float = param(120.0, "sector width (deg)", low=1.0, high=360.0)
    beams: int = param(8, "beams B in the codebook; the action set adds silence", low=1)
    beam_width_deg: float = param(15.0, "3 dB width of each beam (deg)", low=0.1)
    sidelobe_floor_db: float = param(30.0, "side-lobe floor below the beam peak (dB)", low=0.0)
    pathloss_exponent: float = param(2.0, "path-loss exponent", low=0.0)
    edge_snr_db: float = param(10.0, "SNR at distance R that calibrates the noise (dB)")
    snr_reference: str = param("omni", "what edge_snr_db refers to: omni antenna or beam peak",
                               choices=("omni", "beam_peak"))
    users: str = param("edge_band", "user placement: narrow cell-edge band, or the whole cell",
                       choices=("edge_band", "cell"))
    band_half_width_deg: float = param(3.0, "edge band: half-width around boresight (deg)", low=0.0)
    band_inner_fraction: float = param(0.9, "edge band: inner radius as a fraction of R", low=0.0,
                                       high=1.0)
    min_distance_m: float = param(10.0, "whole-cell placement: minimum AP-user distance (m)", low=0.0)
    step_deg: float = param(1.0, "random walk: angular step std (deg per slot)", low=0.0)
    step_m: float = param(1.0, "random walk: radial step std (m per slot)", low=0.0)
    reward_offset_bits: float = param(0.0, "per-agent utility offset u_0 in u_k = u_0 - q_k (bits)")
    traffic: TrafficConfig = field(default_factory=_beam_traffic)


@dataclass(frozen=True)
class BaselineConfig:
    """Parameters of the classical baselines (paper Sec. IV-A)."""

    wmmse_max_iters: int = param(100, "WMMSE iterations at most", low=1)
    wmmse_tol: float = param(1e-6, "WMMSE stops when the weighted sum-rate changes less (relative)", low=0.0)
    wmmse_polish_sweeps: int = param(0, "sweeps of discrete coordinate ascent over the power levels "
                                     "after quantizing WMMSE, ideal and delayed alike (0: none, the "
                                     "paper's)", low=0, neutral=0)
    # lowest mean delay on the development episodes; at 15 dB and above it silences nearly no link
    # and is full power (docs/model.md)
    itlinq_m_db: float = param(5.0, "ITLinQ constant M (dB): INR <= M * SNR^eta")
    itlinq_eta: float = param(0.5, "ITLinQ exponent eta", low=0.0, high=1.0)
    # each form's own constants, chosen the same way (docs/model.md); neutral at the default, so
    # the cache keys of stages from before these forms stay as they were
    itlinq_own_snr_m_db: float = param(7.5, "ITLinQ with the candidate's own SNR on both tests (the "
                                       "original paper's form): constant M (dB)", neutral=7.5)
    itlinq_own_snr_eta: float = param(0.5, "ITLinQ with the candidate's own SNR on both tests: exponent "
                                      "eta", low=0.0, high=1.0, neutral=0.5)
    delayed_itlinq_m_db: float = param(2.5, "delayed ITLinQ (on the previous slot's gains): constant M (dB)",
                                       neutral=2.5)
    delayed_itlinq_eta: float = param(0.75, "delayed ITLinQ (on the previous slot's gains): exponent eta",
                                      low=0.0, high=1.0, neutral=0.75)
    descent_max_sweeps: int = param(50, "coordinate descent: Gauss-Seidel sweeps at most", low=1)


@dataclass(frozen=True)
class ModelConfig:
    """The decision transformer (paper Sec. II-B; the paper gives no sizes)."""

    context: int = param(20, "L: slots of history the policy conditions on", low=1)
    d_model: int = param(128, "embedding width", low=4)
    n_layer: int = param(3, "transformer blocks", low=1)
    n_head: int = param(4, "attention heads (must divide d_model)", low=1)
    # 0: dropout doubles the CPU step time and the data leave little to overfit (docs/model.md)
    dropout: float = param(0.0, "dropout probability in training", low=0.0, high=0.9)
    decoding: str = param("greedy", "greedy action choice: the most likely action (greedy), or silent iff "
                          "P(silent) >= silence_threshold, else the most likely nonzero action "
                          "(hierarchical)", choices=("greedy", "hierarchical"))
    silence_threshold: float = param(0.5, "tau of hierarchical decoding: transmit iff P(silent) < tau",
                                     low=0.0, high=1.0)
    # bfloat16 matmuls run several times faster where the CPU has them (docs/scaling.md)
    inference_precision: str = param("float32", "precision of the transformer when it acts (every rollout: "
                                     "evaluation, exploration, validation); training stays float32",
                                     choices=("float32", "bfloat16"), neutral="float32")
    # a target above every return-to-go of the data asks for what no episode did (docs/model.md)
    cap_return_to_go: bool = param(False, "cap the target still to collect at the training data's largest "
                                   "return-to-go (false: the paper's plain decrement)", neutral=False)
    # an episode costlier than the data's best is met at its own pace (docs/model.md)
    extrapolate_return_to_go: bool = param(False, "condition each agent on the lower of its target and its "
                                           "return so far extrapolated to the episode's end (false: the "
                                           "target, the paper's)", neutral=False)


@dataclass(frozen=True)
class PretrainConfig:
    """Offline pretraining with the cross-entropy of Eq. (offline loss)."""

    epochs: int = param(20, "epochs; each ends with a greedy evaluation", low=1)
    steps_per_epoch: int = param(150, "optimizer steps per epoch", low=1)
    batch_size: int = param(64, "windows of L slots per step (any agent, any episode)", low=1)
    learning_rate: float = param(6e-4, "AdamW peak learning rate", low=0.0, low_open=True)
    weight_decay: float = param(1e-4, "AdamW weight decay", low=0.0)
    warmup_steps: int = param(300, "linear warmup steps, then cosine decay to 10%", low=0)
    grad_clip: float = param(1.0, "gradient-norm clip", low=0.0, low_open=True)
    seed: int = param(0, "seed of initialization, window sampling and dropout", low=0, high=MAX_SEED)
    # a missed transmission delays every queued bit a slot (docs/experiments/backlog-weighting/README.md)
    loss_weighting: str = param("uniform", "each slot's weight in the cross-entropy: the same (uniform), or "
                                "its agent's backlog after arrivals, so an empty queue weighs nothing "
                                "(backlog)", choices=("uniform", "backlog"), neutral="uniform")
    metric_episodes: int = param(1, "dataset episodes (the first ones, also trained on) on which each "
                                 "epoch measures imitation: accuracy on queued slots, transmit/silent "
                                 "and level errors (0: none)", low=0)
    threads: int = param(1, "torch intra-op threads of the run: the result depends on it; one thread is "
                         "what every reproduction runs", low=1, neutral=1)


@dataclass(frozen=True)
class FinetuneConfig:
    """Online fine-tuning (paper Sec. II-C and II-D); the paper gives no values for these.

    Every stability and coordination mechanism of Sec. II-D has a switch here, on by default; the
    value that turns it off is named in its doc.
    """

    # 180 exploratory + 10 validations x 2 episodes = the paper's 200 episodes (docs/finetuning.md)
    iterations: int = param(180, "iterations; each collects one exploratory episode; scenario "
                            "default: beam 160", low=1)
    seed: int = param(0, "seed of exploration episodes, exploration draws and batch sampling", low=0,
                      high=MAX_SEED)
    actor_steps: int = param(20, "actor updates per iteration", low=0)
    critic_steps_per_actor_step: int = param(2, "critic updates before each actor update", low=1)
    batch_size: int = param(32, "context blocks of L slots per update (any agent, any episode)", low=1)
    actor_learning_rate: float = param(1e-4, "actor AdamW learning rate", low=0.0, low_open=True)
    critic_learning_rate: float = param(3e-4, "critic Adam learning rate", low=0.0, low_open=True)
    grad_clip: float = param(1.0, "gradient-norm clip (actor and critics)", low=0.0, low_open=True)
    lambda_rl: float = param(1.0, "weight of the critic-guided RL term (0: supervised only, ODT); "
                             "scenario defaults: power 6, beam 5", low=0.0)
    lambda_entropy: float = param(0.01, "weight of the entropy bonus", low=0.0)
    critic_gamma: float = param(0.9, "bootstrapping discount gamma_c of the critic", low=0.0, high=0.999)
    polyak: float = param(0.005, "kappa: target networks move this fraction per step (1: no targets)",
                          low=0.0, low_open=True, high=1.0)
    critic_reward: str = param("log", "critic's reward: r / s (linear) or sign(r) log1p(|r| / s) (log), "
                               "s the offline data's mean per-slot |r|", choices=("linear", "log"))
    # Not in the paper (its critic learns r_k); the team reward helps power only (docs/finetuning.md)
    critic_reward_scope: str = param("own", "reward the critics learn for agent k: its own r_k (own) or "
                                     "the mean over all agents of r_m (team); scenario default: power team",
                                     choices=("own", "team"))
    critic_hidden: int = param(256, "hidden width of the two-layer critic MLPs", low=1)
    twin_critics: bool = param(True, "bootstrap on the minimum of two critics (False: one critic)")
    neighbor_actions: bool = param(True, "critic conditioned on the neighbors' concurrent actions")
    critic_warmup_iterations: int = param(5, "iterations of critic-only updates, actor frozen (0: off)",
                                          low=0)
    lambda_rl_ramp_iterations: int = param(20, "iterations over which lambda_rl ramps from 0 (0: off)",
                                           low=0)
    anchor_episodes: int = param(10, "highest-return offline episodes kept as anchors (0: off)", low=0)
    anchor_fraction: float = param(0.25, "share of every mini-batch drawn from the anchors", low=0.0,
                                   high=1.0)
    replay_episodes: int = param(100, "online episodes kept in replay, oldest dropped first", low=1)
    return_weighted: bool = param(True, "sample episodes with probability increasing in their return")
    return_temperature: float = param(1.0, "softmax temperature on standardized returns", low=0.0,
                                      low_open=True)
    running_max_target: bool = param(True, "collection target = running max of observed returns")
    exploration_epsilon: float = param(0.01, "per-slot probability an agent is an exploration centre",
                                       low=0.0, high=1.0)
    exploration_hold_slots: int = param(4, "slots an exploratory action is held (1: no extension)", low=1)
    # False: imitating exploratory actions degrades the policy (docs/finetuning.md)
    imitate_exploration: bool = param(False, "CE also imitates exploratory actions (critics always see them)")
    # the start learned with pretrain.loss_weighting; the third experiment decides (docs/finetuning.md)
    loss_weighting: str = param("uniform", "each agent-slot's weight in the actor's cross-entropy: the same "
                                "(uniform), or its agent's backlog after arrivals (backlog), as "
                                "pretrain.loss_weighting", choices=("uniform", "backlog"), neutral="uniform")
    exploration_correlated: bool = param(True, "a trigger reaches the centre's whole neighborhood")
    # Not in the paper: a trust region against drift from the pretrained policy (docs/finetuning.md)
    lambda_kl: float = param(0.0, "weight of KL(pi_initial || pi), a trust region around the pretrained "
                             "policy (0: off); scenario default: power 1", low=0.0)
    # "selected" pulls drift back towards the best policy seen, not the first (docs/finetuning.md)
    kl_reference: str = param("initial", "centre of the KL trust region: the policy the run started from "
                              "(initial), or the policy validation selected last (selected; the same as "
                              "initial without validation episodes, no effect at lambda_kl = 0); "
                              "scenario default: power selected", choices=("initial", "selected"))
    validation_episodes: int = param(2, "greedy validation episodes a validated policy plays, disjoint "
                                     "from the evaluation and exploration episodes (0: none); "
                                     "scenario default: beam 8", low=0)
    validate_every: int = param(20, "iterations between validated policies: the policies after 0, n, "
                                "2n, ... updates and the last one play the validation episodes; "
                                "scenario default: beam 40", low=1)
    select_on_validation: bool = param(True, "model.pt is the policy with the best validation score "
                                       "(validation_criterion) seen, the pretrained one included (False: "
                                       "the last policy)")
    # "relative": under the mean, the heaviest drop alone decides the selection (docs/finetuning.md)
    validation_criterion: str = param("relative", "score of a policy on the validation episodes: mean return "
                                      "(mean), or mean over episodes of return / |return of the run's "
                                      "first policy| (relative: every episode weighs alike)",
                                      choices=("mean", "relative"))
    # the return weighs each link by its neighborhood, the metric is delay (docs/finetuning.md)
    validation_cost: str = param("return", "what a validation episode measures: the per-agent mean return "
                                 "(return), or minus the mean packet delay in ms, every packet counted, "
                                 "an undelivered one at its age (delay)", choices=("return", "delay"),
                                 neutral="return")
    # one noisy draw must not replace a good start (docs/finetuning.md, the deciding experiment)
    selection_rule: str = param("best", "how validation replaces the kept policy: a higher validation score "
                                "(best), or a one-sided paired t-test on the per-episode log cost ratio "
                                "against the kept policy at selection_alpha, no episode above "
                                "selection_runaway_ratio x its cost (paired)", choices=("best", "paired"),
                                neutral="best")
    selection_alpha: float = param(0.05, "paired selection: significance level of the one-sided test",
                                   low=0.0, high=0.5, low_open=True, neutral=0.05)
    selection_runaway_ratio: float = param(1.25, "paired selection: a candidate costing more than this "
                                           "multiple of the kept policy's cost on any validation episode "
                                           "is refused", low=1.0, neutral=1.25)
    checkpoint_every: int = param(10, "iterations between checkpoints (replay is saved every iteration)",
                                  low=1)
    snapshots: bool = param(True, "save the actor at every checkpoint (snapshots/iteration_NNNN/model.pt), "
                            "so that selection rules replay without retraining", neutral=ALWAYS)
    threads: int = param(1, "torch intra-op threads of the run: the result depends on it; one thread is "
                         "what every reproduction runs", low=1, neutral=1)


@dataclass(frozen=True)
class ReproduceConfig:
    """The offline datasets ``hodt reproduce`` collects (paper Sec. IV-A, IV-B), and the further
    held-out and test episodes its report scores every method on. Each scenario's registry entry
    names its datasets (``Scenario.datasets``, ``Scenario.dataset_episodes`` per preset), and the
    scenario layer of the config sets these fields from it; empty or 0, ``hodt reproduce`` takes the
    registry's paper-preset values."""

    chains: str = param("expert,medium", "the chains (dataset, pretraining, fine-tuning) a reproduction has",
                        choices=("expert,medium", "expert", "medium"))
    expert_policy: str = param("", "behavior policy of the expert dataset (empty: the scenario's)")
    medium_policy: str = param("", "behavior policy of the medium dataset (empty: the scenario's)")
    dataset_episodes: int = param(0, "episodes per dataset (0: the scenario's)", low=0)
    dataset_action_noise: float = param(0.0, "epsilon: share of queued agent-slots on which the behavior "
                                        "policy plays a uniformly random action while its own choice is "
                                        "recorded as the label (0: none, the paper's datasets)",
                                        low=0.0, high=1.0, neutral=0.0)
    dataset_polish_sweeps: int = param(0, "baselines.wmmse_polish_sweeps of the teacher that collects the "
                                       "datasets only; the baselines scored keep baselines' own (0: none, "
                                       "the paper's datasets)", low=0, neutral=0)
    # Here, not in ``evaluation``: they feed no training stage, so changing them reruns only this
    # scoring; why one common episode is not enough: docs/model.md.
    held_out_seed: int = param(100, "evaluation seed of the report's further held-out episodes", low=0,
                               high=MAX_SEED)
    held_out_episodes: int = param(8, "further held-out episodes every method plays (0: none)", low=0)
    # The sealed test set: its own seed purpose ("test"), disjoint from every other episode by
    # construction, scored once at the end of a reproduction after a line in the test ledger; no
    # default was chosen on it. Seed 0's episodes are retired to development (docs/model.md).
    test_seed: int = param(1, "seed of the sealed test episodes (seed purpose test)", low=0, high=MAX_SEED)
    test_episodes: int = param(48, "sealed test episodes every method plays at the end (0: none)", low=0)


@dataclass(frozen=True)
class EvaluationConfig:
    """The common held-out evaluation episode(s), scored identically for every method."""

    # Seed 4's episode is a heavy drop like the paper's; how it was chosen: docs/evaluation-episode.md
    seed: int = param(4, "evaluation seed; its streams are disjoint from every training seed", low=0,
                      high=MAX_SEED)
    episodes: int = param(1, "evaluation episodes (batched)", low=1)
    batch_gib: float = param(4.0, "scoring plays together at most this much estimated memory (GiB) of "
                             "episodes; more are played in consecutive batches, each episode's score "
                             "unchanged", low=0.001, neutral=ALWAYS)


@dataclass(frozen=True)
class Config:
    """Root of the configuration tree."""

    power: PowerConfig = field(default_factory=PowerConfig)
    beam: BeamConfig = field(default_factory=BeamConfig)
    baselines: BaselineConfig = field(default_factory=BaselineConfig)
    model: ModelConfig = field(default_factory=ModelConfig)
    pretrain: PretrainConfig = field(default_factory=PretrainConfig)
    finetune: FinetuneConfig = field(default_factory=FinetuneConfig)
    reproduce: ReproduceConfig = field(default_factory=ReproduceConfig)
    evaluation: EvaluationConfig = field(default_factory=EvaluationConfig)


def online_episodes(f: FinetuneConfig, from_scratch: bool = False) -> dict[str, int]:
    """Every episode a fine-tuning run plays in the network that feeds training or selection: one
    exploratory episode per iteration (and a first random one from scratch), and the validation
    episodes of every validated policy (the evaluation episodes feed neither)."""
    exploratory = f.iterations + (1 if from_scratch else 0)
    validated = -(-f.iterations // f.validate_every) + 1 if f.validation_episodes else 0
    validation = validated * f.validation_episodes
    return {"exploratory": exploratory, "validation": validation, "total": exploratory + validation}


# The two fine-tuning algorithms, as a layer after the scenario's defaults: ``hodt`` is the
# defaults (the paper's mechanisms and hodt's additions, docs/finetuning.md); ``paper`` switches
# every addition off: the critic learns the agent's own r_k on a linear scale, no KL trust region,
# no validation episodes (the online budget is one episode per iteration) and the last policy is
# kept, and the cross-entropy imitates every action of the batch. It fine-tunes the same starts as
# hodt (the datasets and pretraining are the scenario's), and spends the same online budget
# as hodt, every episode exploratory (``layers`` sets its iterations). lambda_RL keeps the scenario's
# value: the paper has the term and gives no value (docs/model.md).
ALGORITHMS: dict[str, dict[str, Any]] = {
    "hodt": {},
    "paper": {
        "finetune.critic_reward": "linear",
        "finetune.critic_reward_scope": "own",
        "finetune.lambda_kl": 0.0,
        "finetune.kl_reference": "initial",
        "finetune.select_on_validation": False,
        "finetune.validation_episodes": 0,
        "finetune.imitate_exploration": True,
        "finetune.selection_rule": "best",
        "finetune.validation_cost": "return",
    },
}


# the algorithms that spend the budget hodt spends under the same preset and scenario, all of it
# as exploratory iterations
EXPLORES_HODTS_BUDGET = frozenset({"paper"})


PRESETS: dict[str, dict[str, Any]] = {
    "paper": {},
    "quick": {
        "power.traffic.slots": 200,
        "beam.traffic.slots": 200,
        "pretrain.epochs": 4,
        "pretrain.steps_per_epoch": 40,
        "pretrain.warmup_steps": 20,
        "finetune.iterations": 20,
        "finetune.actor_steps": 10,
        "finetune.critic_warmup_iterations": 2,
        "finetune.lambda_rl_ramp_iterations": 5,
        "model.d_model": 64,
        "model.n_layer": 2,
    },
}


def _check(path: str, value, meta) -> None:
    if isinstance(value, float) and not math.isfinite(value):
        raise UserError(f"config {path}={value} must be a finite number")
    low, high, choices = meta.get("low"), meta.get("high"), meta.get("choices")
    if choices is not None and value not in choices:
        raise UserError(f"config {path}={value!r} must be one of {', '.join(map(str, choices))}")
    if low is not None and (value < low or (meta.get("low_open") and value == low)):
        sign = ">" if meta.get("low_open") else ">="
        raise UserError(f"config {path}={value} must be {sign} {low}")
    if high is not None and value > high:
        raise UserError(f"config {path}={value} must be <= {high}")


def validate(node, prefix: str = "") -> None:
    """Check every field of a config tree against its declared range."""
    for f in dataclasses.fields(node):
        value = getattr(node, f.name)
        path = f"{prefix}{f.name}"
        if dataclasses.is_dataclass(value):
            validate(value, path + ".")
        else:
            _check(path, value, f.metadata)
    if isinstance(node, BeamConfig):
        tiled = node.beams * node.beam_width_deg
        if abs(tiled - node.sector_width_deg) > 1e-9 * node.sector_width_deg:
            raise UserError(
                f"config {prefix}beams x {prefix}beam_width_deg = {tiled:g} deg must tile "
                f"{prefix}sector_width_deg = {node.sector_width_deg:g} deg; change them together"
            )
        if node.band_half_width_deg > node.sector_width_deg / 2:
            raise UserError(
                f"config {prefix}band_half_width_deg={node.band_half_width_deg} must be <= half of "
                f"{prefix}sector_width_deg ({node.sector_width_deg / 2:g}): users stay in their sector"
            )
    if isinstance(node, FinetuneConfig) and node.select_on_validation and node.validation_episodes == 0:
        raise UserError(
            f"config {prefix}select_on_validation=True needs {prefix}validation_episodes >= 1 "
            f"(or set {prefix}select_on_validation=False)"
        )
    if isinstance(node, FinetuneConfig) and node.selection_rule == "paired" and node.validation_episodes < 2:
        raise UserError(f"config {prefix}selection_rule=paired tests on paired episodes: it needs "
                        f"{prefix}validation_episodes >= 2")
    if isinstance(node, ModelConfig) and node.d_model % node.n_head:
        raise UserError(f"config {prefix}n_head={node.n_head} must divide {prefix}d_model={node.d_model}")
    if isinstance(node, PowerConfig) and node.max_power_dbm < node.min_power_dbm:
        raise UserError(
            f"config {prefix}max_power_dbm={node.max_power_dbm} must be >= "
            f"{prefix}min_power_dbm={node.min_power_dbm}"
        )
    if isinstance(node, PowerConfig):
        _check_channel_fields(node, prefix)


# fields that only one kind of large-scale channel reads
PAPER_CHANNEL_FIELDS = ("cell_radius_m", "min_distance_m", "pathloss_intercept_db", "pathloss_slope_db")
TR38901_FIELDS = ("inter_site_distance_m", "carrier_frequency_hz", "indoor_probability")


def _check_channel_fields(node: PowerConfig, prefix: str) -> None:
    """A 38.901 channel needs Sionna; a field the chosen channel does not read must stay at its
    default, so that a setting never goes silently unused."""
    if node.channel != "paper" and importlib.util.find_spec("sionna") is None:
        raise UserError(f"config {prefix}channel={node.channel} needs Sionna: install the extra with "
                        "`uv sync --extra sionna`")
    unread = TR38901_FIELDS if node.channel == "paper" else PAPER_CHANNEL_FIELDS
    default = PowerConfig()
    for name in unread:
        if getattr(node, name) != getattr(default, name):
            raise UserError(f"config {prefix}{name} is not read by {prefix}channel={node.channel}; "
                            f"leave it at {getattr(default, name):g} or choose another channel")


def _integer(raw) -> int:
    """An integer read exactly: digits as they are (never through a float, which rounds above
    2^53), and a float-looking value only when it is a whole number a float holds exactly."""
    if isinstance(raw, bool):
        raise ValueError
    if isinstance(raw, int):
        return raw
    try:
        return int(str(raw).strip())
    except ValueError:
        as_float = float(raw)
        if not as_float.is_integer() or abs(as_float) >= 2**53:
            raise ValueError from None
        return int(as_float)


def _coerce(path: str, target_type, raw):
    """``raw`` (a CLI string or a value) as the field's type."""
    if target_type is bool and isinstance(raw, str):
        if raw.lower() not in ("true", "false"):
            raise UserError(f"config {path} expects true or false, got {raw!r}")
        return raw.lower() == "true"
    try:
        if target_type is int:
            return _integer(raw)
        if target_type is float:
            return float(raw)
    except (TypeError, ValueError, OverflowError):
        kind = "an integer" if target_type is int else "a number"
        raise UserError(f"config {path} expects {kind}, got {raw!r}") from None
    return raw


# fields that lost their experiment: their value then (what hodt does now) and the last commit that
# had them (docs/experiments/README.md)
RETIRED = {
    "model.action_head": ("flat", "86abdd1"),
    "pretrain.mask_forced_silent": (False, "86abdd1"),
    "pretrain.weight_average_decay": (0.0, "86abdd1"),
    "finetune.rl_objective": ("expected", "e5651e6"),
}


def check_retired(values: dict, what: str) -> None:
    """Refuse a saved or given config (dotted path -> value) that sets a retired field to anything but
    what hodt does now; one line naming the commit that had the field."""
    for path, value in values.items():
        if path in RETIRED and value != RETIRED[path][0]:
            kept, commit = RETIRED[path]
            raise UserError(f"{what}: {path}={value} is retired (hodt now does {path}={kept}); "
                            f"hodt at commit {commit} has it")


def override(node, path: str, raw, _prefix: str = ""):
    """A copy of ``node`` with the dotted field ``path`` set to ``raw`` (a string or a value)."""
    if not _prefix and path in RETIRED:
        kept, commit = RETIRED[path]
        raise UserError(f"config field {path} is retired (hodt does {path}={kept}); hodt at commit {commit} "
                        "has it")
    head, _, rest = path.partition(".")
    names = {f.name: f for f in dataclasses.fields(node)}
    if head not in names:
        where = _prefix.rstrip(".") or "config"
        raise UserError(f"unknown config field {_prefix}{head}; {where} has {', '.join(sorted(names))}")
    current = getattr(node, head)
    if rest:
        if not dataclasses.is_dataclass(current):
            raise UserError(f"config field {_prefix}{head} has no sub-field {rest!r}")
        return dataclasses.replace(node, **{head: override(current, rest, raw, f"{_prefix}{head}.")})
    if dataclasses.is_dataclass(current):
        raise UserError(f"config field {_prefix}{head} is a section; set one of its fields")
    default = names[head].default
    field_type = type(default) if default is not dataclasses.MISSING else str
    return dataclasses.replace(node, **{head: _coerce(_prefix + head, field_type, raw)})


def layers(
    preset: str = "paper", overrides: dict[str, Any] | None = None,
    scenario_defaults: dict[str, Any] | None = None, scenario: str = "", algorithm: str = "hodt",
) -> list[tuple[str, dict[str, Any]]]:
    """The named layers of dotted overrides on top of the defaults, in the order they apply:
    the preset, the scenario's defaults, the algorithm (``ALGORITHMS``), the user's ``--set``."""
    if preset not in PRESETS:
        raise UserError(f"unknown preset {preset!r}; expected one of {', '.join(PRESETS)}")
    if algorithm not in ALGORITHMS:
        raise UserError(f"unknown algorithm {algorithm!r}; expected one of {', '.join(ALGORITHMS)}")
    named = [(f"preset {preset}", PRESETS[preset]), (f"scenario {scenario}".strip(), scenario_defaults or {})]
    switches = dict(ALGORITHMS[algorithm])
    if algorithm in EXPLORES_HODTS_BUDGET:
        switches["finetune.iterations"] = online_episodes(resolve(named)[0].finetune)["total"]
    return [*named, (f"algorithm {algorithm}", switches), ("--set", overrides or {})]


def resolve(named_layers: list[tuple[str, dict[str, Any]]]) -> tuple[Config, dict[str, str]]:
    """The default tree with each layer applied in order, validated, and for every field a layer
    set, the name of the last one that did."""
    config, origin = Config(), {}
    for name, values in named_layers:
        for path, value in values.items():
            config = override(config, path, value)
            origin[path] = name
    validate(config)
    return config, origin


def load(
    preset: str = "paper", overrides: dict[str, Any] | None = None,
    scenario_defaults: dict[str, Any] | None = None,
) -> Config:
    """The default tree with a preset, then ``scenario_defaults`` (a scenario's
    ``Scenario.defaults``; ``hodt.scenarios.load_config`` looks them up by name), then the
    explicit overrides applied; validated."""
    return resolve(layers(preset, overrides, scenario_defaults))[0]


def leaves(node, prefix: str = ""):
    """``(dotted path, value)`` of every field of a config tree, depth first."""
    for f in dataclasses.fields(node):
        value = getattr(node, f.name)
        if dataclasses.is_dataclass(value):
            yield from leaves(value, f"{prefix}{f.name}.")
        else:
            yield f"{prefix}{f.name}", value


def parse_assignments(items: list[str]) -> dict[str, str]:
    """``["a.b=1", ...]`` -> ``{"a.b": "1"}`` for the CLI's ``--set``."""
    out = {}
    for item in items:
        key, sep, value = item.partition("=")
        if not sep or not key:
            raise UserError(f"--set expects FIELD=VALUE (e.g. power.traffic.slots=200), got {item!r}")
        out[key.strip()] = value.strip()
    return out


def to_dict(node) -> dict:
    return dataclasses.asdict(node)


def key_dict(node) -> dict:
    """``to_dict`` without the fields at their neutral value: what a result depends on."""
    out = {}
    for f in dataclasses.fields(node):
        value = getattr(node, f.name)
        neutral = f.metadata.get("neutral")
        if neutral is ALWAYS or (neutral is not None and value == neutral):
            continue
        out[f.name] = key_dict(value) if dataclasses.is_dataclass(value) else value
    return out


def from_dict(cls, values: dict, _prefix: str = ""):
    """Rebuild a (nested) config dataclass from ``dataclasses.asdict`` output, validated. A retired
    field is dropped at the value hodt keeps, and refused at any other (``RETIRED``)."""
    check_retired({f"{_prefix}{k}": v for k, v in values.items() if not isinstance(v, dict)}, "saved config")
    kwargs = {}
    for f in dataclasses.fields(cls):
        if f.name not in values:
            continue
        value = values[f.name]
        default = f.default_factory() if f.default_factory is not dataclasses.MISSING else f.default
        kwargs[f.name] = (from_dict(type(default), value, f"{_prefix}{f.name}.")
                          if dataclasses.is_dataclass(default) else value)
    node = cls(**kwargs)
    validate(node)
    return node


def computed_under(saved: dict | None, config: Config) -> bool:
    """Whether results computed under the config ``saved`` (``to_dict`` output) are ``config``'s:
    equal but for fields at their neutral value, as stage keys compare (``key_dict``); a field
    added since then takes its default."""
    if saved is None:
        return False
    try:
        cached = from_dict(Config, saved)
    except (UserError, TypeError, ValueError):
        return False
    return key_dict(cached) == key_dict(config)
