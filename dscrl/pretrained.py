"""Trained pairs shipped inside the package: ``dscrl eval --pretrained turtlebot3/loop``.

A pair file holds what evaluating one Table I row needs: the run's resolved config, the *unaligned*
pair (the planner pre-trained on phi alone and the controller trained on random goals) and the
*aligned* pair (both after alignment). ``dscrl publish RUN --name ROBOT/TASK`` writes one from a
finished ``dscrl train`` run into ``dscrl/data/pretrained/`` and records it in ``index.json``
with its source and the figures of its check evaluation.

Why the weights are quantised: all shipped weights together stay under 5 MB (ten planners of
235k parameters and their controllers are 11 MB in float32). Each weight matrix is stored as int8
with one float32 scale per row (symmetric, rounded to nearest; a row's error is at most half its
scale, 1/254 of its largest entry); the aligned pair's matrices share their unaligned counterparts'
scales and are stored as int16 differences of the int8 codes, which are mostly small after
fine-tuning and compress well. Vectors (biases, norms, queries of one row) stay float32. The file
is LZMA-compressed. The frozen map encoder is not stored when it is the packaged one
(``dscrl/planner/weights/``). :func:`publish` evaluates the pair before and after quantisation on the
same held-out maps, so the index records what quantisation changed.
"""

from __future__ import annotations

import datetime
import io
import json
import lzma
import math
import os
from dataclasses import dataclass
from pathlib import Path

import torch

from dscrl.provenance import git_commit
from dscrl.checkpoint import CheckpointError, load_checkpoint, load_file, save_atomic, state_dict_from

PRETRAINED_DIR = Path(__file__).resolve().parent / "data" / "pretrained"
MAX_UNPACKED_BYTES = 256 * 2**20  # a pair unpacks to a few MB; more is not a pair file
INDEX_NAME = "index.json"
FORMAT = "dscrl-pair-1"
SIZE_LIMIT_BYTES = 5_000_000  # every shipped weight file together (the package stays small)
_ENCODER_PREFIX = "encoder."
_MATRIX_MIN_NUMEL = 256  # smaller tensors stay float32: quantising them saves nothing worth the error


# ----------------------------------------------------------------------------- codes
def _quantise(weight: torch.Tensor, scale: torch.Tensor) -> torch.Tensor:
    rows = weight.reshape(weight.shape[0], -1).float()
    return torch.round(rows / scale[:, None]).clamp(-127, 127).to(torch.int8)


def _row_scale(*weights: torch.Tensor) -> torch.Tensor:
    amax = torch.stack([w.reshape(w.shape[0], -1).abs().amax(1).float() for w in weights]).amax(0)
    return torch.where(amax > 0, amax / 127.0, torch.ones_like(amax))


def _is_matrix(value) -> bool:
    return torch.is_tensor(value) and value.is_floating_point() and value.dim() >= 2 and value.numel() >= _MATRIX_MIN_NUMEL


def encode_states(base: dict, tuned: dict | None = None) -> tuple[dict, dict | None]:
    """The codes of ``base`` and, when given, of ``tuned`` (same keys and shapes, e.g. the same
    network after fine-tuning) relative to it. A matrix is ``{"q": int8 [rows, -1], "scale": float32
    [rows], "shape": list}``; a tuned matrix whose base has the same shape is ``{"dq": int16}`` on
    the base's scale. Other tensors are kept in float32 (or as they are, when not floating)."""
    def plain(value):
        return value.detach().float().clone() if torch.is_tensor(value) and value.is_floating_point() else value

    base_codes, tuned_codes = {}, ({} if tuned is not None else None)
    for key, value in base.items():
        other = tuned.get(key) if tuned is not None else None
        if not _is_matrix(value):
            base_codes[key] = plain(value)
            continue
        pair = other is not None and torch.is_tensor(other) and other.shape == value.shape
        scale = _row_scale(value, other) if pair else _row_scale(value)
        q = _quantise(value, scale)
        base_codes[key] = {"q": q, "scale": scale, "shape": list(value.shape)}
        if pair:
            tuned_codes[key] = {"dq": _quantise(other, scale).to(torch.int16) - q.to(torch.int16)}
    if tuned is not None:
        for key, value in tuned.items():
            if key not in tuned_codes:
                tuned_codes[key] = ({"q": _quantise(value, s := _row_scale(value)), "scale": s, "shape": list(value.shape)}
                                    if _is_matrix(value) else plain(value))
    return base_codes, tuned_codes


def decode_states(base_codes: dict, tuned_codes: dict | None = None) -> tuple[dict, dict | None]:
    """The float32 state dicts of :func:`encode_states`'s codes."""
    def matrix(code: dict, q: torch.Tensor) -> torch.Tensor:
        return (q.float() * code["scale"][:, None]).reshape(code["shape"])

    base = {k: matrix(v, v["q"]) if isinstance(v, dict) else v for k, v in base_codes.items()}
    if tuned_codes is None:
        return base, None
    tuned = {}
    for key, code in tuned_codes.items():
        if isinstance(code, dict) and "dq" in code:
            base_code = base_codes[key]
            tuned[key] = matrix(base_code, base_code["q"].to(torch.int16) + code["dq"])
        elif isinstance(code, dict):
            tuned[key] = matrix(code, code["q"])
        else:
            tuned[key] = code
    return base, tuned


# ----------------------------------------------------------------------------- pair files
@dataclass
class PretrainedPair:
    """A shipped pair: ``config`` (the run's resolved options, a dict) and, per column
    (``"unaligned"``, ``"aligned"``), the float32 ``planner`` and ``actor`` state dicts."""

    name: str
    config: dict
    weights: dict
    info: dict

    def state_dicts(self, column: str) -> tuple[dict, dict]:
        if column not in self.weights:
            raise CheckpointError(f"pretrained pair {self.name} has no {column!r} weights "
                                  f"(it has {sorted(self.weights)})")
        return self.weights[column]["planner"], self.weights[column]["actor"]


def _packaged_encoder_state(config: dict) -> dict:
    from dscrl.planner import MapEncoder

    return {_ENCODER_PREFIX + k: v for k, v in MapEncoder.pretrained(on_missing="error").state_dict().items()}


def pack_pair(config: dict, unaligned: dict, aligned: dict, info: dict | None = None) -> bytes:
    """The LZMA-compressed bytes of a pair file; ``unaligned`` and ``aligned`` are
    ``{"planner": state_dict, "actor": state_dict}``. The planner's encoder weights are left out
    when they are the packaged encoder's (restored by :func:`load_pair`)."""
    encoder = _packaged_encoder_state(config)
    planners = {}
    packaged_encoder = True
    for column, pair in (("unaligned", unaligned), ("aligned", aligned)):
        own = {k: v for k, v in pair["planner"].items() if k.startswith(_ENCODER_PREFIX)}
        if own.keys() != encoder.keys() or any(not torch.equal(own[k].float(), encoder[k].float()) for k in own):
            packaged_encoder = False
        planners[column] = pair["planner"]
    if packaged_encoder:
        planners = {c: {k: v for k, v in sd.items() if not k.startswith(_ENCODER_PREFIX)} for c, sd in planners.items()}
    planner_codes = encode_states(planners["unaligned"], planners["aligned"])
    actor_codes = encode_states(unaligned["actor"], aligned["actor"])
    payload = {"format": FORMAT, "config": config, "packaged_encoder": packaged_encoder, "info": info or {},
               "unaligned": {"planner": planner_codes[0], "actor": actor_codes[0]},
               "aligned": {"planner": planner_codes[1], "actor": actor_codes[1]}}
    buffer = io.BytesIO()
    torch.save(payload, buffer)
    return lzma.compress(buffer.getvalue(), preset=9 | lzma.PRESET_EXTREME)


def unpack_pair(data: bytes, name: str = "pair") -> PretrainedPair:
    """A :class:`PretrainedPair` from :func:`pack_pair`'s bytes, loaded with ``weights_only=True``."""
    decompressor = lzma.LZMADecompressor()
    try:
        raw = decompressor.decompress(data, max_length=MAX_UNPACKED_BYTES)
    except lzma.LZMAError as bad:
        raise CheckpointError(f"pretrained pair {name} is not an LZMA-compressed pair file ({bad})") from None
    if not decompressor.eof:  # a crafted file that would unpack without bound
        raise CheckpointError(f"pretrained pair {name} unpacks to more than {MAX_UNPACKED_BYTES:,} bytes or is cut short")
    payload = load_file(io.BytesIO(raw), f"pretrained pair {name}")
    if not isinstance(payload, dict) or payload.get("format") != FORMAT:
        raise CheckpointError(f"pretrained pair {name} is not a {FORMAT} file")
    planners = decode_states(payload["unaligned"]["planner"], payload["aligned"]["planner"])
    actors = decode_states(payload["unaligned"]["actor"], payload["aligned"]["actor"])
    if payload["packaged_encoder"]:
        encoder = _packaged_encoder_state(payload["config"])
        planners = tuple({**encoder, **sd} for sd in planners)
    weights = {"unaligned": {"planner": planners[0], "actor": actors[0]},
               "aligned": {"planner": planners[1], "actor": actors[1]}}
    return PretrainedPair(name, payload["config"], weights, payload["info"])


def read_index(directory: Path | None = None) -> dict:
    path = Path(directory or PRETRAINED_DIR) / INDEX_NAME
    return json.loads(path.read_text()) if path.exists() else {}


def available(directory: Path | None = None) -> list[str]:
    """The names of the shipped pairs (``robot/task``), in the index's order."""
    return list(read_index(directory))


def load_pair(name: str, directory: Path | None = None) -> PretrainedPair:
    """The shipped pair ``name`` (``robot/task``, e.g. ``turtlebot3/loop``)."""
    index = read_index(directory)
    if name not in index:
        shipped = ", ".join(index) or "none"
        raise CheckpointError(f"no pretrained pair {name!r} (shipped: {shipped})")
    path = Path(directory or PRETRAINED_DIR) / index[name]["file"]
    if not path.exists():
        raise CheckpointError(f"pretrained pair {name}: {path} is missing from the package")
    return unpack_pair(path.read_bytes(), name)


def run_pairs(run_dir) -> tuple[dict, dict, dict]:
    """``(config, unaligned, aligned)`` of a finished two-stage run folder: its final checkpoint
    (the aligned pair), its ``planner_phi.pt`` and its random-goal controller (the unaligned pair)."""
    run_dir = Path(run_dir)
    state = load_checkpoint(run_dir / "checkpoint.pt")
    if state.get("counters", {}).get("stage") != "done":
        raise CheckpointError(f"{run_dir} has not finished (stage {state.get('counters', {}).get('stage')!r})")
    control = run_dir / "control_random_goals.pt"
    if not control.exists() and state["config"].get("control_checkpoint"):
        control = Path(state["config"]["control_checkpoint"])
    for needed in (run_dir / "planner_phi.pt", control):
        if not needed.exists():
            raise CheckpointError(f"{needed} is missing: publish needs a two-stage run's unaligned pair")
    unaligned = {"planner": load_file(run_dir / "planner_phi.pt", "planner weights"),
                 "actor": state_dict_from(control, "actor", "controller weights")}
    aligned = {"planner": state["planner"], "actor": state["actor"]}
    return state["config"], unaligned, aligned




def shipped_bytes(directory: Path | None = None) -> int:
    return sum(p.stat().st_size for p in Path(directory or PRETRAINED_DIR).glob("*.pt.xz"))


def publish(run_dir, name: str, directory: Path | None = None, episodes: int = 200, seed: int = 10_000,
            deployment: str = "paper", check: bool = True) -> dict:
    """Writes run ``run_dir``'s pairs as the shipped pair ``name`` and records it in the index, with
    the SR of both columns on ``episodes`` held-out maps (``seed``, ``deployment``) from the run's
    own float32 weights and from the shipped ones (``check``)."""
    robot, _, task = name.partition("/")
    config, unaligned, aligned = run_pairs(run_dir)
    if (robot, task) != (config["robot"], config["task"]):
        raise CheckpointError(f"--name {name} does not match the run's robot/task {config['robot']}/{config['task']}")
    data = pack_pair(config, unaligned, aligned, {"source_run": str(run_dir), "commit": git_commit(),
                                                  "date": datetime.date.today().isoformat()})
    directory = Path(directory or PRETRAINED_DIR)
    directory.mkdir(parents=True, exist_ok=True)
    file = f"{robot}_{task}.pt.xz"
    others = sum(p.stat().st_size for p in directory.glob("*.pt.xz") if p.name != file)
    if others + len(data) > SIZE_LIMIT_BYTES:
        raise CheckpointError(f"publishing {name} ({len(data):,} bytes) would take the shipped weights to "
                              f"{others + len(data):,} bytes, over the {SIZE_LIMIT_BYTES:,} limit")
    entry = {"file": file, "bytes": len(data), "source_run": str(run_dir), "commit": git_commit(),
             "date": datetime.date.today().isoformat()}
    if check:
        shipped = unpack_pair(data, name)
        entry["check"] = {"episodes": episodes, "seed": seed, "deployment": deployment}
        for column, source in (("unaligned", unaligned), ("aligned", aligned)):
            full = evaluate(shipped.config, source["planner"], source["actor"], episodes, seed, deployment)
            packed = evaluate(shipped.config, *shipped.state_dicts(column), episodes, seed, deployment)
            # TtR is NaN when no episode succeeds: null in the index (strict JSON has no NaN)
            entry["check"][column] = {"sr_float32": full.success_rate, "sr_shipped": packed.success_rate,
                                      "ttr_s_float32": _finite_or_none(full.time_to_reach),
                                      "ttr_s_shipped": _finite_or_none(packed.time_to_reach)}
    save_bytes_atomic(directory / file, data)
    index = read_index(directory)
    index[name] = entry
    save_bytes_atomic(directory / INDEX_NAME, (json.dumps(index, indent=1) + "\n").encode())
    return entry


def evaluate(config: dict, planner_weights: dict, actor_weights: dict, episodes: int, seed: int,
             deployment: str = "paper", progress: bool = True):
    """``dscrl.eval.EvalResult`` of a pair (state dicts) of a run whose options were ``config``,
    on ``episodes`` held-out maps of ``seed`` under ``deployment`` (``run``, ``paper``, ``full``)."""
    import dataclasses

    from dscrl.planner.deployment import deployment_for
    from dscrl.recipes.build import evaluate_held_out
    from dscrl.recipes.config import config_from_checkpoint

    cfg = config_from_checkpoint({"config": config})
    if deployment != "run":
        cfg = dataclasses.replace(cfg, **deployment_for(deployment, cfg.robot))
    return evaluate_held_out(cfg, planner_weights, actor_weights, episodes, seed, progress=progress)[0]


def _finite_or_none(value: float):
    return float(value) if math.isfinite(value) else None


def save_bytes_atomic(path: Path, data: bytes) -> None:
    """``data`` to ``path`` through :func:`dscrl.checkpoint.save_atomic`'s temporary-file-and-replace."""
    save_atomic(data, path, keep_previous=False, writer=lambda blob, handle: handle.write(blob))
    os.chmod(path, 0o644)  # package data: readable by every user (the temporary file was private)
