"""What every in-process model shares: torch on demand, device and dtype, the weights check, the model cache.

torch and transformers are imported inside these functions only, so importing this module
costs nothing on the default install. A weights directory is checked before anything is
loaded (one ``ConfigError`` line naming what was expected), and loaded models are kept in one
small per-process cache keyed by (kind, directory, device, dtype): the loop reuses one model
across every rollout and step.
"""

from __future__ import annotations

import json
import os
import threading
from collections import OrderedDict
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from novaplan_core.config import LearnedModelsConfig
from novaplan_core.errors import ConfigError

EXTRA_HINT = 'pip install -e ".[models]" (a GPU user installs the CUDA build of torch first; see the README)'
"""How to get torch and transformers, for error messages."""
WEIGHT_FILES = ("model.safetensors", "model.safetensors.index.json")
"""Weight files a checkpoint directory must hold: safetensors only (a pickled ``.bin`` is never loaded)."""


def require_torch(what: str) -> tuple[Any, Any]:
    """``(torch, transformers)``, or a ``ConfigError`` naming the extra ``what`` needs."""
    try:
        import torch
        import transformers
    except ImportError as exc:
        raise ConfigError(f"{what} needs torch and transformers (the models extra; missing {exc.name}): "
                          f"{EXTRA_HINT}") from exc
    return torch, transformers


def resolve_device(name: str) -> str:
    """A torch device string for ``auto | cpu | cuda | cuda:N`` (auto: CUDA when present, else CPU)."""
    torch, _ = require_torch("an in-process model")
    if name == "auto":
        return "cuda" if torch.cuda.is_available() else "cpu"
    if name == "cpu":
        return "cpu"
    if name == "cuda" or (name.startswith("cuda:") and name[5:].isdigit()):
        if not torch.cuda.is_available():
            raise ConfigError(f"model device {name!r}: this torch ({torch.__version__}) sees no CUDA device; "
                              "use --model-device cpu or auto, or install torch's CUDA build (README)")
        index = int(name[5:]) if ":" in name else 0
        if index >= torch.cuda.device_count():
            raise ConfigError(f"model device {name!r}: only {torch.cuda.device_count()} CUDA device(s)")
        return name
    raise ConfigError(f"model device {name!r}; allowed: auto, cpu, cuda, cuda:N")


def resolve_dtype(name: str, device: str) -> Any:
    """The torch dtype for ``auto | float32 | bfloat16 | float16`` on ``device``."""
    torch, _ = require_torch("an in-process model")
    on_cuda = device.startswith("cuda")
    if name == "auto":
        if not on_cuda:
            return torch.float32
        return torch.bfloat16 if torch.cuda.is_bf16_supported() else torch.float16
    table = {"float32": torch.float32, "bfloat16": torch.bfloat16, "float16": torch.float16}
    if name not in table:
        raise ConfigError(f"model dtype {name!r}; allowed: auto, {', '.join(table)}")
    if name == "float16" and not on_cuda:
        raise ConfigError("model dtype float16 needs a CUDA device (CPU kernels are float32 or bfloat16); "
                          "use --model-dtype float32 or bfloat16 on the CPU")
    return table[name]


def apply_threads(cfg: LearnedModelsConfig) -> None:
    """Set torch's CPU thread count when the configuration gives one."""
    if cfg.torch_threads is not None:
        torch, _ = require_torch("an in-process model")
        torch.set_num_threads(cfg.torch_threads)


@dataclass(frozen=True)
class Checkpoint:
    """A checked local checkpoint directory."""

    path: Path
    """Absolute directory holding config.json and the safetensors weights."""
    model_type: str
    """``model_type`` of its config.json (e.g. "sam3_video", "depth_anything")."""
    config: dict
    """Its config.json, parsed."""


def weights_dir(flag: str, env: str, given: str | os.PathLike | None) -> str:
    """The directory from the flag, else the environment variable; a ``ConfigError`` naming both when neither is set."""
    chosen = str(given) if given else os.environ.get(env, "")
    if not chosen:
        raise ConfigError(f"{flag} DIR (or ${env}) is required: a local checkpoint directory; nothing is "
                          "downloaded at run time")
    return chosen


def check_checkpoint(path: str | os.PathLike, *, flag: str, allowed: dict[str, str], what: str) -> Checkpoint:
    """Check a checkpoint directory before loading: it exists, has config.json of an allowed type and safetensors weights.

    Args:
        flag: the option that named it (for the message), e.g. "--segmenter-weights".
        allowed: model_type -> what that type is, e.g. {"sam3_video": "SAM3 with its video tracker"}.
        what: what the directory should hold, e.g. "a SAM3 checkpoint (facebook/sam3)".
    Raises:
        ConfigError: one line naming the directory, what is wrong and what was expected.
    """
    p = Path(path).expanduser()
    expected = f"expected {what}: config.json with model_type {' or '.join(sorted(allowed))} and {WEIGHT_FILES[0]}"
    if not p.is_dir():
        raise ConfigError(f"{flag} {p}: no such directory; {expected}")
    cfg_file = p / "config.json"
    if not cfg_file.is_file():
        raise ConfigError(f"{flag} {p}: no config.json; {expected}")
    try:
        config = json.loads(cfg_file.read_text())
    except (OSError, json.JSONDecodeError) as exc:
        raise ConfigError(f"{flag} {p}: config.json is not readable JSON ({exc}); {expected}") from exc
    model_type = config.get("model_type") if isinstance(config, dict) else None
    if model_type not in allowed:
        raise ConfigError(f"{flag} {p}: config.json has model_type {model_type!r}; {expected}")
    if not any((p / f).is_file() for f in WEIGHT_FILES):
        raise ConfigError(f"{flag} {p}: no {' or '.join(WEIGHT_FILES)}; {expected}")
    return Checkpoint(path=p.resolve(), model_type=str(model_type), config=config)


class ModelCache:
    """Loaded models by (kind, directory, device, dtype), the least recently used dropped beyond ``max_entries``.

    Thread-safe; a model is loaded once per key even when two threads ask at once.
    """

    def __init__(self, max_entries: int = 4):
        if max_entries < 1:
            raise ConfigError(f"ModelCache max_entries={max_entries}; allowed: >= 1")
        self.max_entries = max_entries
        self._lock = threading.Lock()
        self._entries: OrderedDict[tuple, Any] = OrderedDict()
        self.loads = 0
        """How many times a loader ran (a test reads it to see the cache at work)."""

    def get(self, key: tuple, loader: Callable[[], Any]) -> Any:
        """The cached value for ``key``, loading it with ``loader()`` on first use."""
        with self._lock:
            if key in self._entries:
                self._entries.move_to_end(key)
                return self._entries[key]
            value = loader()
            self.loads += 1
            self._entries[key] = value
            while len(self._entries) > self.max_entries:
                self._entries.popitem(last=False)
            return value

    def clear(self) -> None:
        with self._lock:
            self._entries.clear()


MODEL_CACHE = ModelCache()
"""The process's cache: every adapter loads through it unless given another."""


def dtype_name(dtype: Any) -> str:
    """"float32" for ``torch.float32``."""
    return str(dtype).removeprefix("torch.")
