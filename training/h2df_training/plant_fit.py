"""Fitting the GRU plant model to a bag of engine cycles in PyTorch, and scoring it with the NumPy core.

The network is the paper's encoder-decoder as the public code builds it (see
:mod:`h2df_plant.gru`); its ``state_dict`` keys are the artifact's weight
names, so a fitted network is saved as it is and stepped by
:class:`h2df_plant.gru.GruPlant` without torch.

Training, as the paper's Table 1 where it says something (:class:`FitConfig`):

- Truncated back-propagation over windows of the training series: windows of
  ``window`` cycles every ``stride`` cycles (none across a gap in the cycles),
  shuffled into batches of ``batch_windows``. Each window starts from a zero
  GRU state and its first ``warmup`` cycles only settle that state: they are
  not in the loss. The model forgets fast (from a zero state its NOx, the
  slowest output, settles within about 12 cycles), so a warm-up of 16 gives
  each window the state an open-loop run over the whole series would have,
  without carrying states between shuffled windows.
- The measured previous IMEP is fed in (teacher forcing), as the public code does.
- Loss: weighted mean squared error of the scaled outputs (the scaling maps
  each output's training range to 1, as the RMSPE does). By default IMEP and
  NOx weigh about 8x more than soot and MPRR, which is what the published
  model's training did in effect (its normalisation divides by the range of
  four tests, in which soot and MPRR reach far beyond their usual spread);
  with equal weights the noisy soot and MPRR, which no model predicts well
  (R^2 0.1-0.7), dominate the loss and IMEP and NOx come out worse.
- L2 0.01 as decoupled weight decay (AdamW) on the weight matrices, not the
  biases (as MATLAB's default ``BiasL2Factor = 0``). Decoupled, because with
  Adam an L2 term in the loss is rescaled by the adaptive step, so its
  strength would depend on the loss's scale, which differs from MATLAB's.
- Gradient norm clipped to 1; learning rate 5e-4, times 0.75 every 250 epochs.
- Early stopping: every ``validate_every`` epochs the model runs open loop over
  the whole validation part from a zero state; training stops when that loss
  has not improved ``patience`` times in a row, and the best validated
  weights are kept.
- Seeded and deterministic (``torch.manual_seed``, deterministic algorithms,
  a fixed number of threads): the same data and config give the same weights.
  Training runs on the CPU.
"""

from __future__ import annotations

import dataclasses
import math
import pathlib
import time
from dataclasses import dataclass

import matplotlib
import numpy as np
import torch
from h2df_common.bag import bag_custom_data
from h2df_common.artifact import provenance
from h2df_plant.gru import DEFAULT_ARCHITECTURE, FIT_TRAINER, GruPlant, plant_spec, save_plant
from h2df_common.signals import OUTPUTS
from torch import nn
from tqdm import tqdm

from h2df_training.config import load_config as read_config
from h2df_training.dataset import Cycles, Dataset, load_dataset
from h2df_training.metrics import fit_metrics
from h2df_training.run_files import write_json

matplotlib.use("Agg")
from matplotlib import pyplot as plt  # noqa: E402  (after choosing the non-interactive backend)

PLANT_DIR = "plant"
"""The artifact's directory inside a run directory."""
EVALUATION_METHOD = ("NumPy core of the artifact run open loop over the whole bag from a zero GRU state, measured "
                     "previous IMEP fed in; each split scored on its part of that run; RMSPE relative to max - min "
                     "of the training part's targets")


@dataclass
class FitConfig:
    """Settings of a plant fit; the defaults are the paper's Table 1 where it gives a value."""

    max_epochs: int = 1000
    """Most passes over the training windows (Table 1: 1000)."""
    batch_windows: int = 512
    """Windows per gradient step (Table 1: mini-batch 512)."""
    gradient_clip_norm: float = 1.0
    """Largest norm of the gradient of all weights together (Table 1: gradient threshold 1)."""
    weight_decay: float = 0.01
    """L2 regularisation as decoupled (AdamW) weight decay on the weight matrices (Table 1: L2 0.01)."""
    learning_rate: float = 5e-4
    """Initial learning rate (Table 1)."""
    learning_rate_drop: float = 0.75
    """Factor the learning rate is multiplied with every ``learning_rate_drop_epochs`` (Table 1: 0.75)."""
    learning_rate_drop_epochs: int = 250
    """Epochs between learning-rate drops (Table 1: 250)."""
    patience: int = 3
    """Validations in a row without improvement that stop training (Table 1: validation patience 3)."""
    validate_every: int = 25
    """Epochs between validations (about 250 gradient steps on Test_502); patience 3 then means 75 epochs."""
    window: int = 48
    """Cycles per training window (truncated back-propagation through time)."""
    warmup: int = 16
    """First cycles of each window that only settle the GRU state from zero; they are not in the loss.
    From a zero state the NOx prediction takes about 12 cycles to settle (the sensor's lag)."""
    stride: int = 4
    """Cycles between the starts of consecutive windows (overlapping: about 5,000 windows, 10 batches on Test_502)."""
    loss_weights: list[float] = dataclasses.field(default_factory=lambda: [0.8, 1.0, 0.1, 0.12])
    """Weight of each output's (IMEP, NOx, soot, MPRR) squared scaled error in the loss. The default is
    (Test_502's training range / the published normalisation's range)^2, scaled to NOx = 1: the weighting the
    published model was trained with. All 1 weighs the outputs as the RMSPE does."""
    seed: int = 0
    """Seed of the weight initialisation and of the window shuffling."""
    threads: int = 1
    """CPU threads torch uses; the weights are reproducible for a given number. One thread is
    faster for this small network on a busy 2-core machine: two threads wait on each other (measured 3-5x slower)."""

    def __post_init__(self) -> None:
        if not (isinstance(self.loss_weights, list) and len(self.loss_weights) == len(OUTPUTS)
                and all(isinstance(w, (int, float)) and w > 0 for w in self.loss_weights)):
            raise ValueError(f"loss_weights is {self.loss_weights!r}, expected {len(OUTPUTS)} positive numbers")
        for field in dataclasses.fields(self):
            if field.name == "loss_weights":
                continue
            value = getattr(self, field.name)
            if field.type == "int" and not (isinstance(value, int) and not isinstance(value, bool)):
                raise ValueError(f"{field.name} is {value!r}, expected an integer")
            if field.type == "float" and not isinstance(value, (int, float)):
                raise ValueError(f"{field.name} is {value!r}, expected a number")
            if field.name != "seed" and not value > 0:
                raise ValueError(f"{field.name} is {value!r}, expected a positive value")
        if self.warmup >= self.window:
            raise ValueError(f"warmup ({self.warmup}) must be shorter than window ({self.window})")
        if self.validate_every > self.max_epochs:
            raise ValueError(f"validate_every ({self.validate_every}) exceeds max_epochs ({self.max_epochs}): "
                             "training would never be validated")


def load_config(path: str | pathlib.Path | None) -> FitConfig:
    """The defaults, overridden by the keys of the YAML or JSON file ``path`` (if given)."""
    return read_config(FitConfig(), path)


class PlantNetwork(nn.Module):
    """The GRU encoder-decoder in torch, on scaled inputs and outputs; ``state_dict`` = artifact weights."""

    def __init__(self, architecture: dict = DEFAULT_ARCHITECTURE):
        super().__init__()
        e1, e2, e3 = architecture["encoder_sizes"]
        d1, d2 = architecture["decoder_sizes"]
        hidden = architecture["hidden_size"]
        self.fc1, self.fc2, self.fc3 = nn.Linear(architecture["input_size"], e1), nn.Linear(e1, e2), nn.Linear(e2, e3)
        self.gru = nn.GRU(e3, hidden, batch_first=True)
        self.fc4, self.fc5 = nn.Linear(hidden, d1), nn.Linear(d1, d2)
        self.fc6 = nn.Linear(d2, architecture["output_size"])

    def forward(self, x: torch.Tensor, h0: torch.Tensor | None = None) -> tuple[torch.Tensor, torch.Tensor]:
        """Scaled outputs (B, T, 4) and the last state (1, B, hidden) for scaled inputs ``x`` (B, T, 5)."""
        encoded = torch.relu(self.fc3(torch.relu(self.fc2(torch.relu(self.fc1(x))))))
        states, h = self.gru(encoded, h0)
        return self.fc6(torch.relu(self.fc5(torch.relu(self.fc4(states))))), h


@dataclass
class TrainingSummary:
    """How a fit went."""

    epochs: int
    """Epochs run."""
    best_epoch: int
    """Epoch of the kept weights (the best validation)."""
    best_val_loss: float
    """Validation loss (weighted MSE of scaled outputs) of the kept weights."""
    stopped_because: str
    """``"patience"`` or ``"max_epochs"``."""
    seconds: float
    """Wall-clock time of the training loop."""
    history: list[dict]
    """Per validation: epoch, learning rate, mean training loss of that epoch, validation loss."""


def _tensors(data: Dataset, cycles: Cycles) -> tuple[torch.Tensor, torch.Tensor]:
    """Scaled inputs (N, 5) and outputs (N, 4) of ``cycles`` as float32 tensors."""
    return (torch.tensor(data.scaling.scale_inputs(cycles), dtype=torch.float32),
            torch.tensor(data.scaling.scale_outputs(cycles.outputs), dtype=torch.float32))


def window_starts(cycle: np.ndarray, window: int, stride: int) -> np.ndarray:
    """The first sample of each training window: every ``stride``-th sample whose ``window`` samples are
    consecutive engine cycles (``cycle`` (N,), increasing), so that no window runs across a gap in the bag (a
    cycle lost, a sample left out for a non-finite value)."""
    starts = np.arange(0, len(cycle) - window + 1, stride)
    return starts[cycle[starts + window - 1] - cycle[starts] == window - 1]


def train_network(data: Dataset, config: FitConfig, progress: bool = True) -> tuple[PlantNetwork, TrainingSummary]:
    """Fit a :class:`PlantNetwork` to ``data.train``, early-stopped on ``data.val``; see the module docstring."""
    starts = window_starts(data.train.cycle, config.window, config.stride)
    if not len(starts):
        raise ValueError(f"the training part has no {config.window} consecutive cycles for one window (of "
                         f"{len(data.train)} samples); use a longer bag, one with fewer gaps, or a shorter window")
    torch.set_num_threads(config.threads)
    torch.use_deterministic_algorithms(True)
    torch.manual_seed(config.seed)
    shuffle = torch.Generator().manual_seed(config.seed)

    train_x, train_y = _tensors(data, data.train)
    val_x, val_y = _tensors(data, data.val)
    starts = torch.from_numpy(starts)
    offsets = torch.arange(config.window)
    weights = torch.tensor(config.loss_weights, dtype=torch.float32) / sum(config.loss_weights)

    def loss_of(predicted: torch.Tensor, measured: torch.Tensor) -> torch.Tensor:
        """Weighted mean squared error of scaled outputs (..., 4)."""
        return torch.mean(torch.sum(weights * (predicted - measured) ** 2, dim=-1))

    network = PlantNetwork()
    matrices = [p for name, p in network.named_parameters() if "weight" in name]
    biases = [p for name, p in network.named_parameters() if "bias" in name]
    optimiser = torch.optim.AdamW([{"params": matrices, "weight_decay": config.weight_decay},
                                   {"params": biases, "weight_decay": 0.0}], lr=config.learning_rate)
    schedule = torch.optim.lr_scheduler.StepLR(optimiser, config.learning_rate_drop_epochs, config.learning_rate_drop)

    best_loss, best_epoch, best_state = math.inf, 0, None
    history, misses, stopped_because = [], 0, "max_epochs"
    began = time.perf_counter()
    bar = tqdm(range(1, config.max_epochs + 1), desc="plant fit", unit="epoch", disable=None if progress else True)
    for epoch in bar:
        network.train()
        losses = []
        for batch in starts[torch.randperm(len(starts), generator=shuffle)].split(config.batch_windows):
            rows = batch[:, None] + offsets                  # (windows, window) sample indices
            predicted, _ = network(train_x[rows])            # each window from a zero state
            loss = loss_of(predicted[:, config.warmup:], train_y[rows][:, config.warmup:])
            optimiser.zero_grad()
            loss.backward()
            nn.utils.clip_grad_norm_(network.parameters(), config.gradient_clip_norm)
            optimiser.step()
            losses.append(loss.item())
        learning_rate = schedule.get_last_lr()[0]
        schedule.step()
        if epoch % config.validate_every:
            continue

        network.eval()
        with torch.no_grad():   # one open-loop run over the whole validation part, from a zero state
            val_loss = loss_of(network(val_x[None])[0][0], val_y).item()
        history.append({"epoch": epoch, "learning_rate": learning_rate,
                        "train_loss": float(np.mean(losses)), "val_loss": val_loss})
        if val_loss < best_loss:
            best_loss, best_epoch, misses = val_loss, epoch, 0
            best_state = {key: value.clone() for key, value in network.state_dict().items()}
        else:
            misses += 1
        bar.set_postfix(train=f"{np.mean(losses):.2e}", val=f"{val_loss:.2e}", best_epoch=best_epoch)
        if misses >= config.patience:
            stopped_because = "patience"
            break
    bar.close()
    network.load_state_dict(best_state)
    return network, TrainingSummary(epoch, best_epoch, best_loss, stopped_because,
                                    time.perf_counter() - began, history)


def network_weights(network: PlantNetwork) -> dict[str, np.ndarray]:
    """The network's ``state_dict`` as float64 NumPy arrays (the artifact's ``weights.npz``)."""
    return {key: value.detach().cpu().numpy().astype(np.float64) for key, value in network.state_dict().items()}


def evaluate(plant: GruPlant, data: Dataset, splits=("train", "val", "test")) -> dict[str, tuple[np.ndarray, dict]]:
    """Per split: the predicted outputs (N, 4) and their ``fit_metrics`` (RMSPE relative to ``data.train_range``).

    One open-loop run of ``plant`` over all samples of ``data`` from a zero
    state, fed the measured previous IMEP; each split is scored on its part of
    that run, so validation and test start from the state the cycles before
    them left, as in a long run on the engine (:data:`EVALUATION_METHOD`).
    """
    everything = data.split("all")
    predicted, _ = plant.simulate(everything.actuation, everything.imep_prev)
    return {split: (predicted[data.rows(split)],
                    fit_metrics(predicted[data.rows(split)], data.split(split).outputs, data.train_range))
            for split in splits}


def fit_plant(bag: str | pathlib.Path, config: FitConfig, run_dir: str | pathlib.Path,
              progress: bool = True) -> dict:
    """Fit a plant to ``bag`` and write the run directory; return its metrics (as ``metrics.json``).

    ``run_dir`` gets the artifact (``plant/``), ``metrics.json`` (train, val
    and test, scored by the NumPy core), ``config.json`` (the resolved
    config), ``training.json`` (the validation history) and PNG plots: the
    test part's four outputs over time, predicted against measured, a scatter
    plot of each, and the loss curves. Raises ``FileExistsError`` if
    ``run_dir`` exists, before training.
    """
    run_dir = pathlib.Path(run_dir)
    if run_dir.exists():
        raise FileExistsError(f"{run_dir} exists; a run directory is never overwritten: choose another --out")
    data = load_dataset(bag)
    network, summary = train_network(data, config, progress)

    weights = network_weights(network)
    spec = plant_spec(data.scaling.input_offset, data.scaling.input_scale,
                      data.scaling.output_offset, data.scaling.output_scale,
                      provenance({"samples": data.sha256, **_source_hash(data.bag)}, dataclasses.asdict(config),
                                 config.seed, data=str(data.bag), trainer=FIT_TRAINER))
    scored = evaluate(GruPlant(weights, spec), data)
    metrics = {"data": str(data.bag), "method": EVALUATION_METHOD,
               "samples": {split: len(data.split(split)) for split in scored},
               **{split: split_metrics for split, (_, split_metrics) in scored.items()}}
    metrics["training"] = {k: v for k, v in dataclasses.asdict(summary).items() if k != "history"}
    spec["metrics"] = metrics

    run_dir.mkdir(parents=True)
    save_plant(run_dir / PLANT_DIR, weights, spec)
    write_json(run_dir / "metrics.json", metrics)
    write_json(run_dir / "config.json", dataclasses.asdict(config))
    write_json(run_dir / "training.json", summary.history)
    plot_test(run_dir, data.test, scored["test"][0])
    plot_losses(run_dir / "loss.png", summary)
    return metrics


def _source_hash(bag: pathlib.Path) -> dict[str, str]:
    """The hash of the file a bag was imported from, as its metadata states it (empty for a recorded bag)."""
    custom = bag_custom_data(bag)
    return {custom["source_file"]: custom["source_sha256"]} if "source_sha256" in custom else {}


def plot_test(run_dir: pathlib.Path, test: Cycles, predicted: np.ndarray) -> None:
    """``test_timeseries.png`` (the four outputs over the test cycles) and ``test_scatter.png``."""
    figure, axes = plt.subplots(len(OUTPUTS), 1, figsize=(12, 9), sharex=True)
    for i, (ax, signal) in enumerate(zip(axes, OUTPUTS)):
        ax.plot(test.cycle, test.outputs[:, i], color="0.3", lw=0.8, label="measured")
        ax.plot(test.cycle, predicted[:, i], color="tab:red", lw=0.8, label="GRU plant (open loop)")
        ax.set_ylabel(f"{signal.name} [{signal.unit}]")
    axes[0].legend(loc="upper right")
    axes[-1].set_xlabel("cycle")
    figure.suptitle("test part: predicted against measured")
    figure.tight_layout()
    figure.savefig(run_dir / "test_timeseries.png", dpi=110)
    plt.close(figure)

    figure, axes = plt.subplots(1, len(OUTPUTS), figsize=(14, 3.8))
    for i, (ax, signal) in enumerate(zip(axes, OUTPUTS)):
        ax.scatter(test.outputs[:, i], predicted[:, i], s=3, alpha=0.5)
        low, high = test.outputs[:, i].min(), test.outputs[:, i].max()
        ax.plot([low, high], [low, high], color="k", lw=0.8)
        ax.set_xlabel(f"measured {signal.name} [{signal.unit}]")
        ax.set_ylabel(f"predicted {signal.name}")
    figure.tight_layout()
    figure.savefig(run_dir / "test_scatter.png", dpi=110)
    plt.close(figure)


def plot_losses(path: pathlib.Path, summary: TrainingSummary) -> None:
    """The training and validation loss at each validation, log scale."""
    epochs = [h["epoch"] for h in summary.history]
    figure, ax = plt.subplots(figsize=(7, 4))
    ax.semilogy(epochs, [h["train_loss"] for h in summary.history], label="training (windows)")
    ax.semilogy(epochs, [h["val_loss"] for h in summary.history], label="validation (open loop)")
    ax.axvline(summary.best_epoch, color="0.5", ls=":", label=f"kept: epoch {summary.best_epoch}")
    ax.set_xlabel("epoch")
    ax.set_ylabel("weighted MSE of scaled outputs")
    ax.legend()
    figure.tight_layout()
    figure.savefig(path, dpi=110)
    plt.close(figure)
