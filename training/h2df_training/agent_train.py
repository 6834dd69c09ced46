"""Training PPO and TD3 agents (Stable-Baselines3) on ``H2DF-v0``, with a learning curve and an exported policy.

Defaults (:class:`TrainConfig`) are the paper's Table 2 where SB3 has the
knob: Adam, learning rate 1e-4, discount 0.99, gradient clipping 2 (PPO's
``max_grad_norm``; SB3's TD3 has no gradient clipping, so there is none for
TD3), replay buffer 100,000 (TD3). Chosen here for speed on 2 CPU cores:

- 16 engines in one :class:`h2df_training.env.H2dfVecEnv` (one batched NumPy
  call per cycle for all of them: the env costs little next to the networks);
- small networks, two hidden layers of 64 for actor and critic (the policy
  then acts in about 6 us in NumPy; the task is a smooth 16-to-4 map);
- PPO: rollouts of 128 cycles x 16 engines = 2,048 transitions, 5 epochs of
  mini-batches of 256 (few large batches: torch's per-call overhead dominates
  on small networks); TD3: mini-batches of 256, 4 gradient steps per
  16-transition vector step (a replay ratio of 1/4);
- one torch thread: the networks are too small to gain from more, and other
  work shares the two cores.

The learning curve: every ``eval_every`` environment steps the current policy
runs deterministically on the same ``eval_episodes`` episodes (fixed seeds);
their mean return against environment steps is the curve, with the return of
a uniformly random policy on the same episodes as the baseline. Training
stops at ``timesteps``, at ``time_limit_s`` or when the mean return reaches
``stop_mean_return``.

The exported policy is the model of the best evaluation (the highest mean
return on the evaluation episodes), not necessarily the last: returns
fluctuate by some percent from one evaluation to the next late in training.

A training run is a directory: ``policy/`` (the exported artifact,
``h2df_agent.policy``), ``best_model.zip``, ``sb3_model.zip`` (the last
model) and ``checkpoints/`` (SB3's own format, for further training), ``sb3_progress.csv`` (SB3's statistics of
its updates: losses, entropy, ...; with ``--tensorboard`` also ``tensorboard/``), ``learning_curve.json`` and ``.png``,
``metrics.json``, ``config.json`` (the resolved configuration) and ``bag/``, a
rosbag2 MCAP bag with the learning curve (``diagnostic_msgs/DiagnosticArray``
on ``/h2df/learning_curve``, one message per evaluation, stamped with the
environment steps as engine time, the figures as key-values) and the final
policy's evaluation episodes cycle by cycle (as a validation run's bag).
"""

from __future__ import annotations

import dataclasses
import importlib.util
import pathlib
import time
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np
import torch
from h2df_agent.observation import observation_scaling
from h2df_agent.policy import load_policy, plant_sha256
from h2df_common import signals
from h2df_common.bag import BagWriter
from h2df_common.msgtypes import message_class
from h2df_common.artifact import provenance
from h2df_plant.gru import load_plant
from h2df_common.stamps import stamp_from_ns
from h2df_common.topics import BAG_DIR
from stable_baselines3 import PPO, TD3
from stable_baselines3.common.callbacks import BaseCallback, CheckpointCallback
from stable_baselines3.common.logger import CSVOutputFormat, Logger, TensorBoardOutputFormat
from stable_baselines3.common.noise import NormalActionNoise
from tqdm import tqdm

from h2df_training.config import finite_number, positive_number, require, whole_number
from h2df_training.env import EnvConfig, H2dfBatch, H2dfVecEnv
from h2df_training.episode_bag import CYCLE_NS, EngineCycle, Header, LoadReference, declare_episode_topics, write_episode
from h2df_training.learning_curves import plot_learning_curve
from h2df_training.plant_cores import make_plant_core
from h2df_training.policy_export import export_policy
from h2df_training.rollout import Rollout, episode_metrics, run_closed_loop
from h2df_training.run_files import write_json


ALGORITHMS = {"ppo": PPO, "td3": TD3}
POLICY_DIR = "policy"
LEARNING_CURVE_TOPIC = "/h2df/learning_curve"
LEARNING_CURVE_TYPE = "diagnostic_msgs/msg/DiagnosticArray"
AT_LEAST_0 = "at least 0 (a whole number)"
AT_LEAST_1 = "at least 1 (a whole number)"
POSITIVE = "a finite number above 0"
"""The rules (for :func:`h2df_training.config.require`) that settings below share."""


@dataclass(frozen=True)
class PpoConfig:
    """PPO settings beyond the shared ones (SB3 ``PPO`` arguments)."""

    timesteps: int = 3_000_000
    """Environment steps to train for (5 to 10 minutes on this machine, depending on other load)."""
    n_steps: int = 128
    """Cycles each engine runs per rollout: 2,048 transitions with 16 engines."""
    batch_size: int = 256
    """Transitions per gradient step."""
    n_epochs: int = 5
    """Passes over each rollout."""
    gae_lambda: float = 0.95
    """GAE's lambda."""
    clip_range: float = 0.2
    """PPO's clipping of the probability ratio."""
    ent_coef: float = 0.0
    """Weight of the entropy bonus."""
    log_std_init: float = -1.0
    """Initial log standard deviation of the Gaussian policy: 0.37, a third of the action range's half
    (SB3's default 0 explores across the whole actuator range, which the rate limits then cut)."""

    def __post_init__(self) -> None:
        require(self, ("timesteps", "n_steps", "n_epochs"), AT_LEAST_1, whole_number(1))
        require(self, ("batch_size",), "at least 2 (a whole number; SB3 normalises the advantages per batch)",
                whole_number(2))
        require(self, ("gae_lambda",), "a number in [0, 1]", lambda v: finite_number(v) and 0.0 <= v <= 1.0)
        require(self, ("clip_range",), POSITIVE, positive_number)
        require(self, ("ent_coef",), "a finite number of at least 0", lambda v: finite_number(v) and v >= 0.0)
        require(self, ("log_std_init",), "a finite number", finite_number)


@dataclass(frozen=True)
class Td3Config:
    """TD3 settings beyond the shared ones (SB3 ``TD3`` arguments)."""

    timesteps: int = 400_000
    """Environment steps to train for (6 to 13 minutes on this machine, depending on other load)."""
    batch_size: int = 256
    """Transitions per gradient step."""
    learning_starts: int = 10_000
    """Transitions collected with random actions before learning starts."""
    gradient_steps: int = 4
    """Gradient steps after each vector step (16 transitions with 16 engines)."""
    action_noise_std: float = 0.1
    """Standard deviation of the Gaussian exploration noise on actions in [-1, 1]."""
    tau: float = 0.005
    """Soft update coefficient of the target networks."""
    policy_delay: int = 2
    """Critic updates per actor update."""

    def __post_init__(self) -> None:
        require(self, ("timesteps", "batch_size", "gradient_steps", "policy_delay"), AT_LEAST_1, whole_number(1))
        require(self, ("learning_starts",), AT_LEAST_0, whole_number(0))
        require(self, ("action_noise_std",), "a finite number of at least 0", lambda v: finite_number(v) and v >= 0.0)
        require(self, ("tau",), "a number in (0, 1]", lambda v: finite_number(v) and 0.0 < v <= 1.0)


@dataclass(frozen=True)
class TrainConfig:
    """A training run; the defaults are the paper's Table 2 where SB3 has the knob (see the module docstring)."""

    algo: str = "ppo"
    """``"ppo"`` or ``"td3"``."""
    seed: int = 0
    """Seed of the networks, the exploration and the training episodes."""
    n_envs: int = 16
    """Engines stepped together in the vectorised env."""
    learning_rate: float = 1e-4
    """Adam's learning rate (Table 2)."""
    gamma: float = 0.99
    """Discount factor (Table 2)."""
    max_grad_norm: float = 2.0
    """Gradient clipping threshold (Table 2); PPO only: SB3's TD3 does not clip gradients."""
    buffer_size: int = 100_000
    """Replay buffer size (Table 2); TD3 only."""
    net_arch: tuple[int, ...] = (64, 64)
    """Hidden layer sizes of the actor and of the critic."""
    threads: int = 1
    """Torch threads."""
    eval_every: int = 100_000
    """Environment steps between evaluations of the learning curve."""
    eval_episodes: int = 8
    """Fixed-seed episodes of each evaluation."""
    eval_seed: int = 1_000_000
    """Seed of the first evaluation episode (episode i has eval_seed + i); far from the training seeds."""
    checkpoint_every: int = 500_000
    """Environment steps between SB3 checkpoints."""
    stop_mean_return: float | None = None
    """Stop once an evaluation's mean return reaches this (``None``: never)."""
    time_limit_s: float | None = None
    """Stop after this much wall time (``None``: no limit)."""
    timesteps: int | None = None
    """Environment steps to train for; ``None`` takes the algorithm's (``ppo.timesteps`` or ``td3.timesteps``)."""
    training_plants: tuple[str, ...] = ()
    """GRU plant artifacts trained on beside the plant given to :func:`train_agent` (which observes and is
    evaluated on): the engines are dealt out over all of them in turn, so that the policy does not learn one
    model's quirks (for example other fits of the same data, or the published MATLAB model)."""
    env: EnvConfig = field(default_factory=EnvConfig)
    """The training episodes (and the evaluation episodes): plant start, noise, reference, reward weights,
    state augmentation (``env.augment``)."""
    ppo: PpoConfig = field(default_factory=PpoConfig)
    """PPO's own settings."""
    td3: Td3Config = field(default_factory=Td3Config)
    """TD3's own settings."""

    def __post_init__(self) -> None:
        if self.algo not in ALGORITHMS:
            raise ValueError(f"algo is {self.algo!r}; choose one of {', '.join(ALGORITHMS)}")
        if isinstance(self.net_arch, (str, int)) or not all(whole_number(1)(n) for n in self.net_arch):
            raise ValueError(f"net_arch must be a list of layer sizes, each at least 1, got {self.net_arch!r}")
        object.__setattr__(self, "net_arch", tuple(self.net_arch))
        if isinstance(self.training_plants, str) or not all(isinstance(p, str) and p for p in self.training_plants):
            raise ValueError(f"training_plants must be a list of GRU plant artifact paths, got {self.training_plants!r}")
        object.__setattr__(self, "training_plants", tuple(self.training_plants))
        if self.n_envs < 1 + len(self.training_plants):
            raise ValueError(f"n_envs ({self.n_envs}) must be at least the number of plants trained on "
                             f"({1 + len(self.training_plants)})")
        require(self, ("n_envs", "eval_every", "eval_episodes", "checkpoint_every", "threads", "buffer_size"),
                AT_LEAST_1, whole_number(1))
        require(self, ("timesteps",), AT_LEAST_1 + " or empty (the algorithm's)",
                lambda v: v is None or whole_number(1)(v))
        require(self, ("seed", "eval_seed"), AT_LEAST_0, whole_number(0))
        require(self, ("learning_rate", "max_grad_norm"), POSITIVE, positive_number)
        require(self, ("gamma",), "a number in (0, 1]", lambda v: finite_number(v) and 0.0 < v <= 1.0)
        require(self, ("time_limit_s",), POSITIVE + " or empty (no limit)",
                lambda v: v is None or positive_number(v))
        require(self, ("stop_mean_return",), "a finite number or empty (never)",
                lambda v: v is None or finite_number(v))

    @property
    def total_timesteps(self) -> int:
        """The environment steps to train for."""
        return self.timesteps if self.timesteps is not None else getattr(self, self.algo).timesteps


def make_model(config: TrainConfig, env: H2dfVecEnv) -> PPO | TD3:
    """The SB3 model of ``config.algo`` on ``env``, on the CPU."""
    shared = {"learning_rate": config.learning_rate, "gamma": config.gamma, "seed": config.seed, "device": "cpu"}
    if config.algo == "ppo":
        p = config.ppo
        return PPO("MlpPolicy", env, n_steps=p.n_steps, batch_size=p.batch_size, n_epochs=p.n_epochs,
                   gae_lambda=p.gae_lambda, clip_range=p.clip_range, ent_coef=p.ent_coef,
                   max_grad_norm=config.max_grad_norm,
                   policy_kwargs={"net_arch": list(config.net_arch), "log_std_init": p.log_std_init}, **shared)
    t = config.td3
    noise = NormalActionNoise(np.zeros(len(signals.ACTUATORS)), np.full(len(signals.ACTUATORS), t.action_noise_std))
    return TD3("MlpPolicy", env, buffer_size=config.buffer_size, learning_starts=t.learning_starts,
               batch_size=t.batch_size, tau=t.tau, train_freq=1, gradient_steps=t.gradient_steps,
               action_noise=noise, policy_delay=t.policy_delay,
               policy_kwargs={"net_arch": list(config.net_arch)}, **shared)


class Evaluator:
    """Runs a policy deterministically on the fixed evaluation episodes of a config."""

    def __init__(self, plant, config: TrainConfig) -> None:
        core, observer = make_plant_core(plant, config.eval_episodes, config.env.augment)
        self.batch = H2dfBatch(core, config.env, observer)
        self.seeds = [config.eval_seed + i for i in range(config.eval_episodes)]

    def run(self, act) -> Rollout:
        """One episode per evaluation seed with ``act`` (observations (n, d) -> actions (n, 4))."""
        return run_closed_loop(act, self.batch, [np.random.default_rng(seed) for seed in self.seeds])

    def random_policy(self, seed: int) -> Rollout:
        """The episodes under uniformly random actions in [-1, 1]^4: the baseline of the learning curve."""
        rng = np.random.default_rng(seed)
        return self.run(lambda observation: rng.uniform(-1.0, 1.0, (len(observation), len(signals.ACTUATORS))))


def summarise(rollout: Rollout) -> dict:
    """Mean and spread of the return, and the mean IMEP RMSE and hard-limit cycles, over a rollout's episodes."""
    episodes = [episode_metrics(rollout, i) for i in range(len(rollout.reference))]
    returns = np.array([e["return"] for e in episodes])
    return {"mean_return": float(returns.mean()), "std_return": float(returns.std()),
            "returns": returns.tolist(),
            "imep_rmse_bar_mean": float(np.mean([e["imep_rmse_bar"] for e in episodes])),
            "cycles_above_any_hard_limit": int(sum(e["cycles_above_any_hard_limit"] for e in episodes))}


def sb3_actor(model: PPO | TD3):
    """``model``'s deterministic action for a batch of observations."""
    return lambda observation: model.predict(observation.astype(np.float32), deterministic=True)[0]


class TrainingMonitor(BaseCallback):
    """Progress bar, learning-curve evaluations, and the stops at a mean return or a wall-time limit.

    Evaluations run when a rollout starts: then the model has been updated on
    every step collected so far (SB3 calls ``on_step`` before it trains on the
    steps). The last evaluation runs when training ends. The model of the best
    evaluation is saved (SB3's format) as the one to export.
    """

    def __init__(self, evaluator: Evaluator, config: TrainConfig, best_model_path: pathlib.Path,
                 on_evaluation: Callable[[dict], None] | None = None) -> None:
        super().__init__()
        self.evaluator, self.config, self.best_model_path = evaluator, config, best_model_path
        self.on_evaluation = on_evaluation
        self.curve: list[dict] = []
        self.best: dict | None = None
        """The evaluation with the highest mean return so far; its model is saved at ``best_model_path``."""
        self.stopped_because = "timesteps"
        self._stop = False
        self._next_eval = 0
        self._began = time.perf_counter()

    def _on_training_start(self) -> None:
        self._began = time.perf_counter()
        self.bar = tqdm(total=self.config.total_timesteps, desc=f"train {self.config.algo}", unit="step",
                        unit_scale=True, disable=None)

    def _evaluate(self) -> None:
        point = {"env_steps": int(self.num_timesteps), "wall_s": time.perf_counter() - self._began,
                 **summarise(self.evaluator.run(sb3_actor(self.model)))}
        self.curve.append(point)
        if self.best is None or point["mean_return"] > self.best["mean_return"]:
            self.best = point
            self.model.save(self.best_model_path)
        self._next_eval = self.num_timesteps + self.config.eval_every
        if self.on_evaluation is not None:
            self.on_evaluation(point)
        self.bar.set_postfix(mean_return=f"{point['mean_return']:.1f}",
                             imep_rmse=f"{point['imep_rmse_bar_mean']:.3f} bar")

    def _on_rollout_start(self) -> None:
        if self.num_timesteps < self._next_eval:
            return
        self._evaluate()
        threshold = self.config.stop_mean_return
        if threshold is not None and self.curve[-1]["mean_return"] >= threshold:
            self.stopped_because = f"mean return {self.curve[-1]['mean_return']:.2f} >= {threshold}"
            self._stop = True

    def _on_step(self) -> bool:
        self.bar.update(self.training_env.num_envs)
        limit = self.config.time_limit_s
        if limit is not None and not self._stop and time.perf_counter() - self._began >= limit:
            self.stopped_because = f"time limit {limit:.0f} s"
            self._stop = True
        return not self._stop

    def _on_training_end(self) -> None:
        reached_threshold = self.stopped_because.startswith("mean return")   # the last evaluation is of the final model
        if not reached_threshold and (not self.curve or self.curve[-1]["env_steps"] != self.num_timesteps):
            self._evaluate()
        self.bar.close()


def check_tensorboard() -> None:
    """Nothing if TensorBoard logging can work; else ``ModuleNotFoundError`` saying what to do."""
    if importlib.util.find_spec("tensorboard") is None:
        raise ModuleNotFoundError("TensorBoard logging needs the tensorboard package, which is not installed "
                                  "(pip install tensorboard); run without --tensorboard: the learning curve is "
                                  "in RUN_DIR/learning_curve.json and .png either way")


def sb3_logger(run_dir: pathlib.Path, tensorboard: bool) -> Logger:
    """SB3's logger for a run: its statistics of each update in ``RUN_DIR/sb3_progress.csv``, with ``tensorboard``
    also in ``RUN_DIR/tensorboard/``; nothing on the screen (the progress bar is there) and nothing outside the run
    directory (SB3's own logger makes a folder in the system's temporary directory for every run)."""
    formats = [CSVOutputFormat(str(run_dir / "sb3_progress.csv"))]
    if tensorboard:
        formats.append(TensorBoardOutputFormat(str(run_dir / "tensorboard")))
    return Logger(folder=str(run_dir), output_formats=formats)


def train_agent(plant: str | pathlib.Path, config: TrainConfig, run_dir: str | pathlib.Path,
                tensorboard: bool = False, on_evaluation: Callable[[dict], None] | None = None) -> dict:
    """Train ``config.algo`` on the GRU plant artifact ``plant`` and write the run directory; return its metrics.

    ``on_evaluation``, if given, is called with each point of the learning curve as it is evaluated.

    Raises ``FileExistsError`` if ``run_dir`` exists and ``ModuleNotFoundError``
    for ``tensorboard`` without the package, before training. The env and the
    SB3 model are made before ``run_dir``: a setting they refuse leaves no run directory.
    """
    run_dir = pathlib.Path(run_dir)
    if run_dir.exists():
        raise FileExistsError(f"{run_dir} exists; a run directory is never overwritten: choose another --out")
    if tensorboard:
        check_tensorboard()
    plant_dir = pathlib.Path(plant).resolve()
    model_plant = load_plant(plant_dir)
    torch.set_num_threads(config.threads)

    plants = [model_plant, *(load_plant(path) for path in config.training_plants)]
    env = H2dfVecEnv(config.n_envs, plants, config.env, observer=model_plant)   # all made before the run directory
    env.seed(config.seed)
    evaluator = Evaluator(model_plant, config)
    model = make_model(config, env)
    run_dir.mkdir(parents=True)
    model.set_logger(sb3_logger(run_dir, tensorboard))
    monitor = TrainingMonitor(evaluator, config, run_dir / "best_model.zip", on_evaluation)
    checkpoints = CheckpointCallback(max(config.checkpoint_every // config.n_envs, 1), str(run_dir / "checkpoints"),
                                     name_prefix=config.algo)
    began = time.perf_counter()
    model.learn(config.total_timesteps, callback=[monitor, checkpoints])
    training_s = time.perf_counter() - began
    model.save(run_dir / "sb3_model.zip")

    random_baseline = summarise(evaluator.random_policy(config.seed))
    resolved = {"plant": str(plant_dir), **dataclasses.asdict(config), "total_timesteps": config.total_timesteps,
                "training_plant_sha256": [plant_sha256(path) for path in (plant_dir, *config.training_plants)]}
    metrics = {"algorithm": config.algo, "augment": config.env.augment, "seed": config.seed,
               "env_steps": int(model.num_timesteps), "training_s": training_s,
               "stopped_because": monitor.stopped_because, "final_evaluation": monitor.curve[-1],
               "selected_evaluation": monitor.best, "random_policy": random_baseline}
    best = ALGORITHMS[config.algo].load(run_dir / "best_model.zip", device="cpu")
    export_policy(best, run_dir / POLICY_DIR, env.observation_names,
                  *observation_scaling(config.env.augment, model_plant.hidden_size, config.env.observation),
                  {"path": str(plant_dir), "sha256": plant_sha256(plant_dir)},
                  provenance({"plant": plant_sha256(plant_dir)}, resolved, config.seed,
                             trainer="h2df agent train", algorithm=config.algo),
                  metrics=metrics, action_mode=config.env.action)

    # The exported NumPy policy on the evaluation episodes: the run's recorded episodes, and a check of the export.
    policy = load_policy(run_dir / POLICY_DIR)
    rollout = evaluator.run(policy.act)
    metrics["numpy_policy_evaluation"] = summarise(rollout)
    write_training_bag(run_dir / BAG_DIR, monitor.curve, rollout, config, plant_dir)
    write_json(run_dir / "learning_curve.json", {"algorithm": config.algo, "augment": config.env.augment,
                                                 "observation": config.env.observation, "action": config.env.action,
                                                 "seed": config.seed, "random_policy": random_baseline,
                                                 "points": monitor.curve})
    write_json(run_dir / "metrics.json", metrics)
    write_json(run_dir / "config.json", resolved)
    plot_learning_curve(run_dir / "learning_curve.png", monitor.curve, random_baseline["mean_return"], monitor.best,
                        f"{config.algo.upper()} {'with' if config.env.augment else 'without'} state augmentation, "
                        f"seed {config.seed}")
    return metrics


def write_training_bag(path: pathlib.Path, curve: list[dict], rollout: Rollout, config: TrainConfig,
                       plant_dir: pathlib.Path) -> None:
    """The run's bag: the learning curve as DiagnosticArrays, then the evaluation episodes cycle by cycle."""
    DiagnosticArray = message_class(LEARNING_CURVE_TYPE)
    DiagnosticStatus = message_class("diagnostic_msgs/msg/DiagnosticStatus")
    KeyValue = message_class("diagnostic_msgs/msg/KeyValue")
    custom = {"algorithm": config.algo, "plant": str(plant_dir), "seed": str(config.seed),
              "learning_curve": f"{LEARNING_CURVE_TOPIC}: one DiagnosticArray per evaluation, stamped with the "
                                "environment steps trained so far times the cycle time",
              "episodes": f"the exported policy on the {config.eval_episodes} evaluation episodes (seeds "
                          f"{config.eval_seed}..), one after the other; each starts with its settled cycle"}
    with BagWriter(path, custom) as bag:
        bag.add_topic(LEARNING_CURVE_TOPIC, LEARNING_CURVE_TYPE)
        for point in curve:
            stamp_ns = point["env_steps"] * CYCLE_NS
            values = [KeyValue(key=key, value=repr(value)) for key, value in point.items() if key != "returns"]
            status = DiagnosticStatus(level=DiagnosticStatus.OK, name="h2df agent train: learning curve",
                                      message=f"{config.algo} after {point['env_steps']} environment steps",
                                      hardware_id=config.algo, values=values)
            bag.write(LEARNING_CURVE_TOPIC, stamp_ns, DiagnosticArray(
                header=Header(stamp=stamp_from_ns(stamp_ns), frame_id="training"), status=[status]))
        declare_episode_topics(bag)
        cycle = 0
        for i in range(len(rollout.reference)):
            cycle = write_episode(bag, rollout, i, config.algo, f"eval_episode_{i}", LoadReference.ORIGIN_GENERATED,
                                  EngineCycle.SOURCE_GRU_PLANT, first_cycle=cycle)
