"""The pretrained agent: a recurrent context tuner, and the one file it ships in.

:class:`ContextTuner` reads the episodes a tank has run so far (their contexts,
``rl_agent.context``: the closed-loop responses under the gains in force, as the HMI records
them) through a GRU and proposes the next gains: log kp, log ki and log(1 + kd), as a step from
those in force. It is never handed the tank's model; what it knows of tanks it learned in
pretraining (``rl_agent.pretrain``), where a privileged teacher, the oracle on each training
tank's own simulation, supplied the gains to aim for.

A model file is ``torch.save`` of a plain dictionary (tensors, numbers, strings: loaded with
``weights_only=True``, so a file cannot run code): its format name and version, the network's
sizes and weights, a SHA-256 of the weights, and the model card (family, training, seeds,
held-out results). :func:`load` refuses, with :class:`ModelFileError` naming the file and why,
anything that is not such a file, is of another format version, or whose weights do not match
their checksum; the trainer loads it before it connects, so nothing reaches the PLC.
"""

from __future__ import annotations

import hashlib
import io
from importlib import resources
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import nn

from hc900 import Tuning
from rl_agent import context

FORMAT = "tanklab-context-tuner"
VERSION = 1
SHIPPED = "context-tuner.pt"  # in rl_agent/pretrained/, with its model card beside it


class ModelFileError(ValueError):
    """A pretrained model file that cannot be used (message: the file and why)."""


class ContextTuner(nn.Module):
    """GRU over episode contexts -> the next gains, as a step in log-gains from those in force."""

    mean: torch.Tensor
    std: torch.Tensor

    def __init__(self, hidden: int = 64, dim: int = context.DIM) -> None:
        super().__init__()
        self.hidden, self.dim = hidden, dim
        self.register_buffer("mean", torch.zeros(dim))
        self.register_buffer("std", torch.ones(dim))
        self.gru = nn.GRU(dim, hidden, batch_first=True)
        last = nn.Linear(hidden, 3)
        nn.init.zeros_(last.weight)  # untrained, it proposes the gains in force
        nn.init.zeros_(last.bias)
        self.head = nn.Sequential(nn.Linear(hidden + 3, hidden), nn.Tanh(), last)

    def normalise(self, contexts: torch.Tensor) -> None:
        """Set the input normalisation from a set of contexts (B, T, dim)."""
        flat = contexts.reshape(-1, self.dim)
        self.mean.copy_(flat.mean(dim=0))
        self.std.copy_(flat.std(dim=0).clamp_min(1e-3))

    def forward(self, ctx: torch.Tensor) -> torch.Tensor:
        """(B, T, dim) contexts -> (B, T, 3): after each episode, the log-gains to write next."""
        z = (ctx - self.mean) / self.std
        h, _ = self.gru(z)
        now = ctx[..., context.GAINS]
        return now + self.head(torch.cat([h, z[..., context.GAINS]], dim=-1))  # type: ignore[no-any-return]

    @torch.no_grad()
    def propose(self, contexts: list[np.ndarray]) -> Tuning:
        """The gains after the episodes whose contexts are ``contexts``, in order."""
        x = torch.from_numpy(np.stack(contexts).astype(np.float32))[None]
        return context.from_log([float(v) for v in self(x)[0, -1]])


def _digest(state: dict[str, torch.Tensor]) -> str:
    h = hashlib.sha256()
    for name in sorted(state):
        h.update(name.encode())
        h.update(state[name].detach().cpu().contiguous().numpy().tobytes())
    return h.hexdigest()


def save(model: ContextTuner, path: Path, card: dict[str, Any]) -> None:
    """Write ``model`` and its ``card`` to ``path`` (atomically)."""
    state = {k: v.detach().cpu().clone() for k, v in model.state_dict().items()}
    blob = {"format": FORMAT, "version": VERSION, "hidden": model.hidden, "dim": model.dim,
            "state": state, "sha256": _digest(state), "card": card}  # fmt: skip
    path.parent.mkdir(parents=True, exist_ok=True)
    buf = io.BytesIO()
    torch.save(blob, buf)
    tmp = path.with_suffix(path.suffix + ".tmp")
    tmp.write_bytes(buf.getvalue())
    tmp.replace(path)


def shipped_path() -> Path:
    """The model that ships with the package."""
    return Path(str(resources.files("rl_agent") / "pretrained" / SHIPPED))


def load(path: Path | None = None) -> tuple[ContextTuner, dict[str, Any]]:
    """The model in ``path`` (default: the shipped one) and its card; ModelFileError if it is
    not a tanklab context tuner of this format version, or is corrupt."""
    path = shipped_path() if path is None else Path(path)
    if not path.is_file():
        raise ModelFileError(f"{path}: no such model file")
    try:
        blob = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as e:  # truncated, garbled, not a torch file, or objects beyond weights
        # one sentence of ours, not torch's text: its advice (weights_only=False) would run
        # whatever code an untrusted file carries
        why = (
            "it holds objects other than weights, and loading those could run code it carries"
            if "not an allowed global" in str(e)  # torch's WeightsUnpickler refused a global
            else "it is corrupt, truncated or not a torch file"
        )
        raise ModelFileError(
            f"{path}: not a readable model file ({why}); use the shipped model "
            "(--pretrained shipped) or build one with `make pretrained`"
        ) from None
    if not isinstance(blob, dict) or blob.get("format") != FORMAT:
        raise ModelFileError(f"{path}: not a tanklab pretrained model (format {FORMAT!r})")
    if blob.get("version") != VERSION:
        raise ModelFileError(
            f"{path}: model format version {blob.get('version')!r}; this tanklab reads version "
            f"{VERSION} (rebuild it with rl-agent pretrain)"
        )
    state = blob.get("state")
    if not isinstance(state, dict) or _digest(state) != blob.get("sha256"):
        raise ModelFileError(f"{path}: its weights do not match their checksum (corrupt)")
    model = ContextTuner(hidden=int(blob["hidden"]), dim=int(blob["dim"]))
    if model.dim != context.DIM:
        raise ModelFileError(f"{path}: reads contexts of {model.dim} values, not {context.DIM}")
    try:
        model.load_state_dict(state)
    except RuntimeError as e:
        raise ModelFileError(f"{path}: its weights do not fit the network: {e}") from e
    model.eval()
    return model, dict(blob.get("card") or {})
