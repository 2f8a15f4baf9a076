"""SHADOW co-training: pursuer and evader learn at the same time in B parallel episodes (SPEC section 4).

The loop, one step of all B lanes at a time (:meth:`CoTraining.step`):

1. both players act (TD3 steering with exploration noise, uniform during the warm-up; PPO
   queries sampled), the game steps, the opponent models predict and record their
   supervision, the Mediator builds the next internal states (:func:`rollout.step_players`);
2. every transition goes to its player's sequence replay, the pursuer's query step to PPO's
   rollout, with the episode starts that reset the memories;
3. lanes whose episode ended start the next training episode (seeds from the "training"
   stream of ``training.seed``; rho and r_sh drawn per episode); when all
   ``training.episodes`` have started, finished lanes idle;
4. learning: one TD3 update per player for every ``td3.update_every`` transitions after the
   warm-up, a PPO update whenever its rollout is full, an opponent-model update whenever its
   sequence buffer is full.

Whom the learners meet is ``training.opponents`` (:mod:`peecctl.core.learning.opponents`): by default
a reference player in every lane (half the lanes for each learner; docs/recipe.md), with
``reference_fraction = 0`` each other everywhere (the paper); lanes may also pair a learner
with a past checkpoint of its opponent. A learner learns only from the lanes it plays in.
``training.curriculum_episodes`` widens rho's range over the first episodes.

Every ``training.validate_every`` finished episodes (and at the end) the current policies
play the ``training.validation_episodes`` fixed validation episodes deterministically (a single
learner, ``training.opponents.learner``, against its first reference opponent), on a
memory of their own, in the precision of held-out evaluation (``evaluation.amp``); the validation metrics, the means of the losses and of the training
episodes since the last validation go to the sink (the run's metrics), and a checkpoint is
written: the policies (kind "checkpoint", kept for every validation) and the whole training
state (:meth:`CoTraining.state_dict`, written as "resume.pt", only the latest kept), from
which :meth:`CoTraining.load_state_dict` continues exactly as an uninterrupted run.
"""

from __future__ import annotations

import contextlib
import copy
import math
import time
from collections import defaultdict
from collections.abc import Callable, Iterable, Mapping
from dataclasses import dataclass, field
from typing import Any, Protocol

import numpy as np
import torch

from peecctl.core.analysis.metrics import compute_metrics
from peecctl.core.foundation.config import PEECConfig
from peecctl.core.foundation.errors import PeecError
from peecctl.core.foundation.seeding import TRAINING, VALIDATION, episode_seeds
from peecctl.core.foundation.serialization import pack
from peecctl.core.foundation.threads import player_pool
from peecctl.core.learning.agents.networks import autocast, precision
from peecctl.core.learning.agents.player import LearningPlayer
from peecctl.core.learning.averaging import average_states, clone_state
from peecctl.core.learning.methods import build_players
from peecctl.core.learning.opponents import (
    CO_TRAINED,
    OTHER_ROLE,
    REFERENCE_MODE,
    VS_REFERENCE_EVADER,
    VS_REFERENCE_PURSUER,
    LaneMix,
    Opponents,
    uses_others,
)
from peecctl.core.learning.shaping import distance_shaping, estimate_error, information_shaping
from peecctl.core.learning.stored import check_compatible, require
from peecctl.core.simulation.game import CAPTURE, SHOT, TIMEOUT, PEECGame
from peecctl.core.simulation.mediator import Mediator
from peecctl.core.simulation.reference import reference_player
from peecctl.core.simulation.rollout import play_episodes, step_players

STATE_VERSION = 1


class TrainingDiverged(PeecError):
    """A loss became NaN, infinite or larger than ``training.max_loss``."""


class Sink(Protocol):
    """Where training writes (a run's ``RunRecorder``, or :class:`MemorySink`)."""

    @property
    def should_stop(self) -> bool: ...

    def log_metrics(self, rows: Iterable[Mapping[str, Any]]) -> Any: ...

    def save_checkpoint(self, obj: Any, *, step: int | None = None, name: str | None = None,
                        keep_last: int | None = None) -> Any: ...


@dataclass
class MemorySink:
    """A sink that keeps everything in memory (tests, benchmarks, Python use)."""

    rows: list[dict] = field(default_factory=list)
    checkpoints: dict[str, Any] = field(default_factory=dict)
    should_stop: bool = False

    def log_metrics(self, rows) -> int:
        rows = [dict(r) for r in rows]
        self.rows.extend(rows)
        return len(rows)

    def save_checkpoint(self, obj, *, step=None, name=None, keep_last=None):
        # a copy, as a file would be: the live state goes on changing with training
        self.checkpoints[name or f"step-{step}"] = copy.deepcopy(obj)

    def curve(self, key: str) -> list[float]:
        return [r["value"] for r in self.rows if r["key"] == key]


def validation_summary(records, width: float) -> dict[str, float]:
    """The validation metrics of a set of episode records: SPEC section 6's definitions from
    :func:`metrics.compute_metrics` (NaN where undefined), plus the mean queries and payoffs."""
    metrics = compute_metrics(records, width=width)
    summary = {name: metrics[name].value for name in ("P_win", "P_shot", "P_timeout", "C_ratio", "C_gap", "T_len")}
    for column, key in (("queries", "queries"), ("pursuer_payoff", "pursuer_payoff"), ("evader_payoff", "evader_payoff")):
        summary[key] = float(records[column].mean())
    return summary


class CoTraining:
    """Co-training of a pursuer (``config.method.name``: SHADOW or a baseline) and a SHADOW evader.

    Parameters: ``config`` the resolved config (its ``training`` section sets the budget and
    protocol); ``device`` torch device for every network; ``stored`` (role, name) ->
    :class:`~peecctl.core.learning.stored.StoredPlayer` of every ``run:...`` the config names
    (frozen opponents, ``training.init_*`` starting points), resolved from the store by the caller.
    """

    def __init__(self, config: PEECConfig, device: str | torch.device = "cpu", stored=None):
        self.config = config
        tc = config.training
        self.device = torch.device(device)
        for key, amp in (("agents.pursuer.amp", config.agents.pursuer.amp), ("agents.evader.amp", config.agents.evader.amp),
                         ("evaluation.amp", config.evaluation.amp)):
            precision(amp, self.device, key)  # bf16 where it cannot run is refused here, before anything is stored
        self.lanes = lanes = min(tc.parallel_episodes, tc.episodes)
        self.players = build_players(config, self.device, tc.seed, lanes)
        stored = dict(stored or {})
        for role, name in (("pursuer", tc.init_pursuer), ("evader", tc.init_evader)):
            if name:  # a learner that starts from a stored run's player (training.init_*)
                start = require(stored, name, role)
                check_compatible(start, config, "init")
                self.players[role].start_from(start.policy, start.learner)
        for player in self.players.values():
            player.explore = True
        # whom the learners meet in each lane (training.opponents); the paper's co-training: None
        self.opponents = Opponents(config, self.players, lanes, seed=tc.seed, device=self.device,
                                   stored=stored) if uses_others(config) else None
        self.acting = self.players if self.opponents is None else self.opponents.players
        # who learns (training.opponents.learner): the other player of a single learner is never computed nor fed
        self.learning = ("pursuer", "evader") if tc.opponents.learner == "both" else (tc.opponents.learner,)
        # what validation plays: the two learners, or a single learner against its first reference opponent
        self.validation_players = dict(self.players)
        if tc.opponents.learner != "both":
            frozen = OTHER_ROLE[tc.opponents.learner]
            self.validation_players[frozen] = self.opponents.validation_opponent(frozen)
        # weight averaging (training.policy_average): validation plays, and checkpoints store, the mean of the
        # learners' acting weights at the last validations, (episodes, live policy states) kept in snapshots
        self.snapshots: list[tuple[int, dict]] = []
        self.averaged = None
        if tc.policy_average > 1:
            self.averaged = build_players(config, self.device, seed=0, lanes=1, learning=False)
            self.validation_players.update({role: self.averaged[role] for role in self.learning})
        # the two players' updates, acting and validation in two threads of one torch thread each
        # instead of one of two (docs/performance.md)
        self.player_pool = player_pool(self.device) if tc.parallel_updates else None
        self.game = PEECGame(lanes, config.game, config.rewards)
        agents = (config.agents.pursuer, config.agents.evader)
        self.shaping = any(agent.distance_shaping > 0 for agent in agents)
        self.information = any(agent.information_shaping > 0 for agent in agents)
        self.mediator = Mediator(self.game, features={role: p.features for role, p in self.players.items()})
        self.validation_seeds = episode_seeds(tc.seed, tc.validation_episodes, VALIDATION)
        # validation against reference players too (training.validation_reference_*): role -> [(name, player)]
        self.validation_references = {
            role: [(name, reference_player(name, config.game)) for name in names]
            for role, names in (("pursuer", tc.validation_reference_pursuer), ("evader", tc.validation_reference_evader))}
        # counters
        self.episodes_started = 0
        self.episodes_done = 0
        self.transitions = 0              # valid transitions of all lanes
        self.validations = 0
        self.validated_untrained = False  # the episode-0 validation is logged (a resume must not log it twice)
        self.train_seconds = 0.0
        self.phase_seconds: dict[str, float] = defaultdict(float)  # acting, experience, validation
        # what happened since the last validation
        self.losses: dict[str, list[float]] = defaultdict(list)
        self.finished: list[tuple[int, int, float, float, int]] = []  # outcome, length, P_p, P_e, queries
        self.payoff = np.zeros((2, lanes))
        self.queries = np.zeros(lanes, dtype=np.int64)
        self.episode_starts = np.zeros(lanes, dtype=bool)
        self._start_episodes(np.arange(lanes))
        self.obs = self.mediator.observations()

    # -- episodes ---------------------------------------------------------------------------------

    @property
    def pursuer(self) -> LearningPlayer:
        return self.players["pursuer"]

    @property
    def evader(self) -> LearningPlayer:
        return self.players["evader"]

    @property
    def done(self) -> bool:
        return self.episodes_done >= self.config.training.episodes

    def _start_episodes(self, lanes: np.ndarray) -> np.ndarray:
        """Start the next training episodes in ``lanes`` (as many as the budget has left)."""
        lanes = lanes[: max(0, self.config.training.episodes - self.episodes_started)]
        if len(lanes):
            seeds = episode_seeds(self.config.training.seed, len(lanes), TRAINING, start=self.episodes_started)
            self.game.reset(seeds, lanes, speed_ratio_range=self._speed_ratio_range(len(lanes)))
            self.mediator.reset(lanes)
            if self.opponents is not None:
                self.opponents.start(lanes, self.episodes_started)
            mask = np.zeros(self.lanes, dtype=bool)
            mask[lanes] = True
            for player in self.acting.values():
                player.reset_lanes(mask)
            self.episode_starts |= mask
            self.payoff[:, lanes] = 0.0
            self.queries[lanes] = 0
            self.episodes_started += len(lanes)
        return lanes

    def _speed_ratio_range(self, count: int):
        """(low, high (count,)) of rho for the next ``count`` episodes under the speed-ratio curriculum
        (``training.curriculum_episodes``), or None: the game's range."""
        tc, (low, high) = self.config.training, self.config.game.speed_ratio
        if tc.curriculum_episodes == 0:
            return None
        start = min(max(tc.curriculum_speed_ratio, low), high)
        progress = np.minimum(1.0, (self.episodes_started + np.arange(count)) / tc.curriculum_episodes)
        return low, start + (high - start) * progress

    # -- one step ---------------------------------------------------------------------------------

    def _learner_reward(self, role: str, reward: np.ndarray, d_before: np.ndarray | None, info,
                        errors: tuple | None) -> np.ndarray:
        """SPEC's reward of ``role``, plus its distance and information shaping when configured
        (peecctl/core/learning/shaping.py) and the pursuer's extra ``shot_penalty``; ``errors`` = (before,
        after) of its estimate, in metres."""
        agent, width = getattr(self.config.agents, role), self.config.game.width
        if agent.distance_shaping > 0:
            reward = reward + distance_shaping(agent.distance_shaping, agent.gamma, role, d_before, info.distance,
                                               info.terminated, width)
        if agent.information_shaping > 0:
            reward = reward + information_shaping(agent.information_shaping, agent.gamma, *errors, info.terminated,
                                                  width)
        if role == "pursuer" and agent.shot_penalty > 0:
            reward = reward - agent.shot_penalty * info.shot
        return reward

    def _estimate_errors(self, obs_pursuer: np.ndarray, obs_evader: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Each player's estimate error (m) in these internal states, against the game's true positions."""
        g = self.config.game
        return (estimate_error(obs_pursuer, self.game.evader_xy, g.width, g.height),
                estimate_error(obs_evader, self.game.pursuer_xy, g.width, g.height))

    def step(self) -> None:
        """One step of every lane, then whatever learning is due."""
        tic = time.perf_counter()
        obs_p, obs_e = self.obs
        starts = self.episode_starts.copy()
        d_before = self.game.distance() if self.shaping else None  # for the distance shaping only
        errors_before = self._estimate_errors(obs_p, obs_e) if self.information else None  # information shaping
        step = step_players(self.game, self.mediator, self.acting["pursuer"], self.acting["evader"], obs_p, obs_e,
                            deterministic=False, pool=self.player_pool)
        toc = time.perf_counter()
        self.phase_seconds["acting"] += toc - tic
        info = step.info
        valid = info.active
        # a learner learns from the lanes it plays in (all of them unless training.opponents says otherwise)
        valid_p = valid if self.opponents is None else valid & self.opponents.learns("pursuer")
        valid_e = valid if self.opponents is None else valid & self.opponents.learns("evader")
        learning = self.learning
        if "pursuer" in learning:
            self.pursuer.record_opponent(self.game.evader_xy, info.observed, valid_p)
        if "evader" in learning:
            self.evader.record_opponent(self.game.pursuer_xy, info.observed, valid_e)
        errors = [None, None]
        if errors_before is not None:
            after = self._estimate_errors(step.next_obs_pursuer, step.next_obs_evader)
            errors = [(errors_before[i], after[i]) for i in range(2)]
        reward_p = self._learner_reward("pursuer", info.reward_pursuer, d_before, info, errors[0])
        reward_e = self._learner_reward("evader", info.reward_evader, d_before, info, errors[1])
        if "pursuer" in learning:
            self.pursuer.observe(obs_p, step.steer_pursuer, step.query, reward_p, step.next_obs_pursuer,
                                 info.terminated, info.truncated, starts, valid_p)
        if "evader" in learning:
            self.evader.observe(obs_e, step.steer_evader, None, reward_e, step.next_obs_evader,
                                info.terminated, info.truncated, starts, valid_e)

        self.transitions += int(valid.sum())
        self.payoff[0] += info.reward_pursuer
        self.payoff[1] += info.reward_evader
        self.queries += info.query
        self.episode_starts[:] = False
        ended = np.flatnonzero(valid & (info.terminated | info.truncated))
        for lane in ended:
            self.finished.append((int(info.outcome[lane]), int(self.game.step_count[lane]),
                                  float(self.payoff[0, lane]), float(self.payoff[1, lane]), int(self.queries[lane])))
        self.episodes_done += len(ended)
        if self.opponents is not None and len(ended):  # whom each ended episode met (PFSP's win rates)
            self.opponents.record_outcomes(ended, info.outcome)
        if len(self._start_episodes(ended)):
            self.obs = self.mediator.observations(step.pursuer_estimate, step.evader_estimate)
        else:
            self.obs = (step.next_obs_pursuer, step.next_obs_evader)
        learn = time.perf_counter()
        self.phase_seconds["experience"] += learn - toc
        learners = [(role, player, obs) for (role, player), obs in zip(self.players.items(), self.obs, strict=True)
                    if role in learning]
        if self.player_pool is None:
            done = [player.learn(obs) for _, player, obs in learners]
        else:  # the players' updates share nothing: each on its own core, every op single-threaded
            futures = [self.player_pool.submit(player.learn, obs, self.player_pool)  # PPO's halves on it too
                       for _, player, obs in learners]
            done = [future.result() for future in futures]
        for (role, _, _), updates in zip(learners, done, strict=True):
            for module, losses in updates:
                self._record(role, module, losses)
        self.phase_seconds["learning"] += time.perf_counter() - learn
        self.train_seconds += time.perf_counter() - tic

    def _record(self, role: str, module: str, losses: Mapping[str, float]) -> None:
        limit = self.config.training.max_loss
        for name, value in losses.items():
            value = float(value)
            if name.endswith("loss") and not (math.isfinite(value) and abs(value) <= limit):
                raise TrainingDiverged(
                    f"the {role}'s {module} {name} is {value:g} at training episode {self.episodes_done} "
                    f"(limit {limit:g}); the run stops here, its last good checkpoint is the last validation's"
                )
            self.losses[f"{role}/{module}/{name}"].append(value)

    # -- validation -------------------------------------------------------------------------------

    @property
    def validation_due(self) -> bool:
        every = self.config.training.validate_every
        return self.episodes_done >= (self.validations + 1) * every or (self.done and self._unvalidated_end())

    def _unvalidated_end(self) -> bool:
        return self.validations * self.config.training.validate_every < self.episodes_done

    def _validate_rows(self, count: bool = True) -> list[dict]:
        """Play validation: ``validation/`` rows of the co-trained pair (:func:`validation_summary`) and, with
        ``training.validation_reference_episodes``, the ``reference/`` rows (:meth:`_reference_summary`)."""
        tic = time.perf_counter()
        co_trained, reference = self._play_validation()
        self.phase_seconds["validation"] += time.perf_counter() - tic
        self.validations += count
        rows = [{"key": f"validation/{k}", "step": self.transitions, "episode": self.episodes_done, "value": v}
                for k, v in validation_summary(co_trained, self.config.game.width).items()]
        if reference is not None:
            rows += [{"key": f"reference/{k}", "step": self.transitions, "episode": self.episodes_done, "value": v}
                     for k, v in self._reference_summary(reference).items()]
        return rows

    def _play_pair(self):
        """The validation seeds played by the validation pair, on separate memories, in ``evaluation.amp``."""
        pursuer, evader = self.validation_players["pursuer"], self.validation_players["evader"]
        with (self.pursuer.separate_memory(), self.evader.separate_memory(),
              autocast(self.device, self.config.evaluation.amp, "evaluation.amp")):  # the precision `peecctl eval` plays in
            return play_episodes(self.config, self.validation_seeds, pursuer, evader, deterministic=True,
                                 pool=self.player_pool)

    def _reference_blocks(self) -> list[tuple[str, int]]:
        """(learner's role, how many reference players it meets) of validation against reference players."""
        return [(role, len(self.validation_references[OTHER_ROLE[role]])) for role in self.learning]

    def _play_validation(self):
        """(co-trained records, reference records or None). Against reference players a block of lanes per
        learner, the j-th lane of a block against the (j mod n)-th of its n reference players on validation
        seed j // n, played in one batch with the co-trained pair's lanes (:class:`LaneMix`, as training mixes
        them; a single learner's co-trained validation plays apart, against its frozen opponent)."""
        count = self.config.training.validation_reference_episodes
        if count == 0:
            return self._play_pair(), None
        mode = {"pursuer": VS_REFERENCE_EVADER, "evader": VS_REFERENCE_PURSUER}  # the lanes each learner plays
        blocks = self._reference_blocks()
        modes = np.concatenate([np.full(count * n, mode[role]) for role, n in blocks])
        seeds = np.concatenate([np.repeat(episode_seeds(self.config.training.seed, count, VALIDATION), n)
                                for _, n in blocks])
        both = len(self.learning) == 2
        co_trained = None if both else self._play_pair()
        if both:  # the co-trained pair's lanes first
            modes = np.concatenate([np.full(len(self.validation_seeds), CO_TRAINED), modes])
            seeds = np.concatenate([self.validation_seeds, seeds])
        learners = {role: self.validation_players[role] if role in self.learning else self.players[role]
                    for role in ("pursuer", "evader")}  # a single learner's other player plays no lane here
        mixes = {role: LaneMix(role, learner, {REFERENCE_MODE[role]: [p for _, p in self.validation_references[role]]},
                               len(modes)) for role, learner in learners.items()}
        for mix in mixes.values():
            mix.modes = modes
        with contextlib.ExitStack() as stack:
            for learner in {id(p): p for p in (*learners.values(), self.pursuer, self.evader)}.values():
                stack.enter_context(learner.separate_memory())
            stack.enter_context(autocast(self.device, self.config.evaluation.amp, "evaluation.amp"))
            records = play_episodes(self.config, seeds, mixes["pursuer"], mixes["evader"], deterministic=True,
                                    pool=self.player_pool)
        if both:
            split = len(self.validation_seeds)
            co_trained, records = records.iloc[:split].reset_index(drop=True), records.iloc[split:].reset_index(drop=True)
        return co_trained, records

    def _reference_summary(self, records) -> dict[str, float]:
        """``<role>_vs_<name>_P_win`` of each learner against each validation reference player
        (``training.validation_reference_*``), their mean per role (the evader's: the P_win it concedes) and
        ``score``, the mean of the pursuer's P_win and the evader's 1 - P_win (of the learners there are).
        The reference players see the learner's observation layout in the batch, as in training's reference
        lanes; the random-steering evader draws its steering from a hash of that observation, so its episodes
        are other draws of the same player than the panel's (flee and the scripted pursuers play as there)."""
        count = self.config.training.validation_reference_episodes
        captured = (records["outcome"] == "capture").to_numpy()
        values, scores, start = {}, [], 0
        for role, n in self._reference_blocks():
            block = captured[start:start + count * n]
            start += count * n
            names = [name for name, _ in self.validation_references[OTHER_ROLE[role]]]
            for j, name in enumerate(names):
                values[f"{role}_vs_{name}_P_win"] = float(block[j::n].mean())
            values[f"{role}_P_win"] = float(np.mean([values[f"{role}_vs_{name}_P_win"] for name in names]))
            scores.append(values[f"{role}_P_win"] if role == "pursuer" else 1.0 - values[f"{role}_P_win"])
        values["score"] = float(np.mean(scores))
        return values

    def _load_averaged(self, keep: bool = True) -> None:
        """The averaged players take this validation's policy (:meth:`policy_state_dict`), and (``keep``) the
        learners' weights now join the snapshots it averages over (not the untrained ones of episode 0, which
        have no checkpoint); nothing without weight averaging."""
        if self.averaged is None:
            return
        state = self.policy_state_dict()["players"]
        for role in self.learning:
            self.averaged[role].load_policy_state_dict(state[role])
        if not keep:
            return
        live = {role: clone_state(p.policy_state_dict()) for role, p in self.players.items()}
        self.snapshots = [*(s for s in self.snapshots if s[0] < self.episodes_done),
                          (self.episodes_done, live)][-self.config.training.policy_average:]

    def validate_untrained(self, sink: Sink) -> None:
        """Validate the untrained policies (episode 0), so every curve starts where learning did."""
        self._load_averaged(keep=False)
        sink.log_metrics(self._validate_rows(count=False))
        self.validated_untrained = True

    def validate(self) -> list[dict]:
        """Play the validation episodes deterministically; metric rows of this validation."""
        self._load_averaged()
        rows = self._validate_rows()
        step, episode = self.transitions, self.episodes_done
        rows += [{"key": f"train/{k}", "step": step, "episode": episode, "value": float(np.mean(v))}
                 for k, v in sorted(self.losses.items())]
        if self.finished:
            done = np.array(self.finished, dtype=float)
            rows += [{"key": f"train/{k}", "step": step, "episode": episode, "value": float(v)} for k, v in {
                "P_win": np.mean(done[:, 0] == CAPTURE), "P_shot": np.mean(done[:, 0] == SHOT),
                "P_timeout": np.mean(done[:, 0] == TIMEOUT), "T_len": done[:, 1].mean(),
                "pursuer_payoff": done[:, 2].mean(), "evader_payoff": done[:, 3].mean(),
                "queries": done[:, 4].mean(),
            }.items()]
        if self.train_seconds > 0:
            rows.append({"key": "speed/episodes_per_s", "step": step, "episode": episode,
                         "value": episode / self.train_seconds})
        if self.opponents is not None:  # this validation's checkpoint joins the pool of past opponents first
            self.opponents.add_checkpoint(episode, self.policy_state_dict())
            rows += self.opponents.metric_rows(step, episode)
        # where the wall time went so far (cumulative seconds); not part of the learning state
        timings = {f"time/{k}_s": v for k, v in self.phase_seconds.items()}
        for role, player in self.players.items():
            timings.update({f"time/{role}/{m}_s": v for m, v in player.update_seconds.items()})
        rows += [{"key": k, "step": step, "episode": episode, "value": v} for k, v in sorted(timings.items())]
        self.losses.clear()
        self.finished.clear()
        return rows

    # -- the whole run ----------------------------------------------------------------------------

    def run(self, sink: Sink, progress: Callable[[CoTraining, dict | None], None] | None = None) -> dict | None:
        """Train until the budget is spent or the sink asks to stop; returns the last validation."""
        last = None
        if not self.validated_untrained and not sink.should_stop:
            self.validate_untrained(sink)
        while not self.done and not sink.should_stop:
            self.step()
            if self.validation_due:
                rows = self.validate()
                last = {r["key"]: r["value"] for r in rows}
                sink.log_metrics(rows)
                self.save(sink)
            if progress is not None:
                progress(self, last)
        return last

    def save(self, sink: Sink) -> None:
        """The policies at this validation, and the whole state for resuming (latest only)."""

        sink.save_checkpoint(pack(self.policy_state_dict()), step=self.episodes_done)
        sink.save_checkpoint(pack(self.state_dict()), name="resume.pt")

    # -- checkpoints ------------------------------------------------------------------------------

    def policy_state_dict(self) -> dict:
        """What evaluation needs: the weights of every player's acting networks; with weight averaging
        (``training.policy_average`` n) the mean of the weights now and at the last n - 1 validations before."""
        players = {role: p.policy_state_dict() for role, p in self.players.items()}
        n = self.config.training.policy_average
        if n > 1:
            earlier = [state for episodes, state in self.snapshots if episodes < self.episodes_done][-(n - 1):]
            players = {role: average_states([*(e[role] for e in earlier), state]) for role, state in players.items()}
        return {"version": STATE_VERSION, "episodes": self.episodes_done, "players": players}

    def state_dict(self) -> dict:
        """Everything that continues this run exactly: learners with their replays and rollouts,
        the game, the Mediator, the counters."""
        return {
            "version": STATE_VERSION, "episodes": self.episodes_done,
            "players": {role: p.state_dict(with_experience=True) for role, p in self.players.items()},
            "game": self.game.state_dict(),
            "mediator": self.mediator.state_dict(),
            "counters": {"episodes_started": self.episodes_started, "episodes_done": self.episodes_done,
                         "transitions": self.transitions, "validations": self.validations,
                         "validated_untrained": self.validated_untrained,
                         "train_seconds": self.train_seconds, "phase_seconds": dict(self.phase_seconds)},
            "since_validation": {"losses": {k: list(v) for k, v in self.losses.items()},
                                 "finished": [list(f) for f in self.finished]},
            "lanes": {"payoff": self.payoff.copy(), "queries": self.queries.copy(),
                      "episode_starts": self.episode_starts.copy(), "obs_pursuer": self.obs[0].copy(),
                      "obs_evader": self.obs[1].copy()},
            "opponents": None if self.opponents is None else self.opponents.state_dict(),
            "snapshots": [(episodes, clone_state(state)) for episodes, state in self.snapshots],
        }

    def load_state_dict(self, state: dict) -> None:
        if state.get("version") != STATE_VERSION:
            raise PeecError(f"checkpoint state version {state.get('version')} is not {STATE_VERSION}")
        for role, player in self.players.items():
            player.load_state_dict(state["players"][role])
        self.game.load_state_dict(state["game"])
        self.mediator.load_state_dict(state["mediator"])
        c = state["counters"]
        self.episodes_started, self.episodes_done = c["episodes_started"], c["episodes_done"]
        self.transitions, self.validations = c["transitions"], c["validations"]
        self.validated_untrained = c.get("validated_untrained", True)
        self.train_seconds = c["train_seconds"]
        self.phase_seconds = defaultdict(float, c.get("phase_seconds", {}))
        self.losses = defaultdict(list, {k: list(v) for k, v in state["since_validation"]["losses"].items()})
        self.finished = [tuple(f) for f in state["since_validation"]["finished"]]
        lanes = state["lanes"]
        self.payoff, self.queries = np.array(lanes["payoff"]), np.array(lanes["queries"])
        self.episode_starts = np.array(lanes["episode_starts"])
        self.obs = (np.array(lanes["obs_pursuer"]), np.array(lanes["obs_evader"]))
        if self.opponents is not None:
            self.opponents.load_state_dict(state["opponents"])
        self.snapshots = [(int(episodes), snapshot) for episodes, snapshot in state.get("snapshots", [])]

