"""Typed configuration of the network and of training, with the two presets.

``paper`` is every size the paper gives (section 3.4). ``cpu`` keeps the same topology with
narrower layers so that a whole curriculum trains in about an hour on a 2-core CPU; see
``PRESET_NOTES`` for exactly what differs and why.
"""

from __future__ import annotations

import dataclasses
import json
import os
import types
import typing
from dataclasses import asdict, dataclass, field
from pathlib import Path

from keydance.data.augment import check_control_augmentation
from keydance.errors import KeydanceError
from keydance.settings import SEED, Range

ABLATIONS = ("one_lstm", "condition_fc", "one_decoder", "no_vfac", "no_key_loss")


@dataclass
class ModelConfig:
    enc_hidden: tuple[int, int] = (512, 256)  # state, velocity encoders and target controller: FC 512, FC 256
    dec_hidden: tuple[int, int] = (512, 256)  # root and state decoders: FC 512, FC 256, output
    tf_heads: int = 8
    tf_head_dim: int = 32  # d_model = heads * head_dim = 256
    tf_ff: int = 256
    tf_layers: int = 2  # encoder layers and decoder layers each
    ctrl_out: int = 256  # final linear of each controller
    window: int = 7  # u, centred on t+1
    lstm_hidden: int = 256
    # ablations of the paper's section 4.2 (all False = the whole model)
    one_lstm: bool = False
    condition_fc: bool = False
    one_decoder: bool = False
    no_vfac: bool = False
    # SPEC 8 option (off = the paper's network): predict an offset from the interpolated pose.
    interp_prior: bool = False

    @property
    def d_model(self) -> int:
        return self.tf_heads * self.tf_head_dim


@dataclass
class LossConfig:
    w_rec: float = 0.3
    w_con: float = 0.2
    w_root: float = 0.15
    w_key: float = 0.2
    w_vfac: float = 0.15
    key_frames: int = 5  # m
    # Geometric losses (bone, contact, velocity, root, key, vfac) are measured in this unit so
    # their magnitudes are comparable to the z-scored reconstruction loss.
    length_unit_cm: float = 10.0
    # L_vfac's unit (cm/frame); 0 = length_unit_cm. Measured in 10 cm, a factor error of 1
    # cm/frame weighs 0.01 and the network learns to ignore its velocity-factor control.
    vfac_unit: float = 0.0
    # L_key's unit (cm); 0 = length_unit_cm. L_key holds the frames near each keyframe to that
    # keyframe's pose, root included; real motion leaves the keyframe, so in 10 cm units the
    # ground truth itself scores about 14 on it (weighted 2.7, against interpolation's 0.2 and a
    # reconstruction term of about 1): the loss's minimum is far from the real motion.
    key_unit: float = 0.0


@dataclass
class TrainConfig:
    lr: float = 1e-4
    batch_size: int = 128
    min_len_start: int = 5
    max_len_start: int = 5
    max_len_growth: int = 1  # per epoch
    min_len_growth: int = 4  # every min_len_every epochs
    min_len_every: int = 5
    max_len_stop: int = 70  # training ends when max_len passes this
    batches_per_epoch: int = 0  # 0 = one pass over the training windows (the paper's epoch)
    # 0 = train until the curriculum ends (the paper's); else exactly this many steps, the
    # curriculum held at its last lengths once it has ended.
    steps: int = 0
    lr_schedule: str = "constant"  # or "cosine": lr down to lr * lr_final at `steps`
    warmup_steps: int = 0  # linear warm-up from 0 to lr
    lr_final: float = 0.05
    decay_start: int = 0  # the cosine starts here (after the warm-up in any case)
    compile: bool = False  # torch.compile the per-frame modules (keydance.model.compiled)
    window_stride: int = 1  # start-frame stride when enumerating a paper epoch's windows
    ss_decay: float = 0.9  # scheduled sampling: beta = ss_decay ** epoch
    ss_min: float = 0.0
    mirror: bool = True
    # Control augmentation (keydance.data.augment.scale_factor_controls): this share of every
    # batch asks for its velocity factors times a scale drawn from vfac_aug_scale, trained on
    # the losses that need no ground-truth in-between poses. 0 = off (the paper's training).
    vfac_aug: float = 0.0
    vfac_aug_scale: tuple[float, float] = (1.0, 1.6)
    # The control-augmented windows' last frame is the keyframe k2, a given pose: its pose and
    # contact reconstruction stays, weighted as this many recorded frames (0 = dropped with the
    # in-between frames). Under no_key_loss nothing else pulls those windows towards k2.
    vfac_aug_arrival: float = 0.0
    # A checkpoint whose network, followed by the following step, gives the control-augmented
    # windows pose targets that meet their scaled request (keydance.training.distil), so they keep their
    # whole L_rec (vfac_aug_arrival then weighs their keyframe k2 as that many frames more);
    # "" = none (the windows drop their pose terms).
    vfac_teacher: str = ""
    # Fast-limb windows: this share of every batch is drawn from the fast_top share of the
    # training windows whose four limbs move fastest for their root's travel
    # (keydance.data.windows.part_ratios): recorded motion, so nothing is dropped from the loss.
    # 0 = off (the paper's uniform draw).
    fast_share: float = 0.0
    fast_top: float = 0.2
    val_lengths: tuple[int, ...] = (10, 30, 50)
    val_stride: int = 25
    val_max_windows: int = 256
    val_every: int = 0  # steps between validations; 0 = at the end of every epoch
    log_every: int = 10
    checkpoint_every: int = 50  # steps
    grad_clip: float = 1.0
    no_key_loss: bool = False
    seed: int = 0
    # A checkpoint whose weights (and normalisation statistics) a new run starts from, with a
    # fresh optimiser and step count: a fine-tune. Its network config and split must be the run's.
    init_from: str = ""


#: Settings this keydance no longer has, with the value that meant "off". A saved config (a
#: checkpoint's) may still carry them: ``from_dict`` drops them, and ``retired_settings`` names
#: those a run had on (such a run cannot be resumed exactly).
RETIRED = {"train": {"tempo": (), "vfac_aug_limbs": False, "vfac_aug_weight": 1.0, "fast_parts": "limbs",
                     "trainable": ()}}


def retired_settings(d: dict) -> list[str]:
    """The retired settings (``RETIRED``) that a saved config dict has on."""
    on = []
    for section, off in RETIRED.items():
        for key, default in off.items():
            value = (d.get(section) or {}).get(key, default)
            if (tuple(value) if isinstance(value, (list, tuple)) else value) != default:
                on.append(f"{section}.{key}")
    return on


def without_retired(d: dict) -> dict:
    """A saved config dict without its retired settings (``RETIRED``)."""
    d = dict(d)
    for section, off in RETIRED.items():
        if isinstance(d.get(section), dict):
            d[section] = {k: v for k, v in d[section].items() if k not in off}
    return d


#: the metadata of a config field that is no setting: a config file cannot set it
#: (``apply_overrides``) and the run does not save it (``settings_dict``)
NOT_A_SETTING = {"setting": False}


def settings_dict(cfg) -> dict:
    """A config dataclass as the plain dict a run saves: ``asdict`` without its top-level
    fields that are no setting (``NOT_A_SETTING``)."""
    d = asdict(cfg)
    for f in dataclasses.fields(cfg):
        if not f.metadata.get("setting", True):
            del d[f.name]
    return d


@dataclass
class RunConfig:
    preset: str = "paper"
    model: ModelConfig = field(default_factory=ModelConfig)
    loss: LossConfig = field(default_factory=LossConfig)
    train: TrainConfig = field(default_factory=TrainConfig)
    ablation: str | None = None
    #: the config file the overrides came from, for errors that can only be found later (a
    #: teacher passed to training is checked against ``train.vfac_teacher``)
    source: str | None = field(default=None, compare=False, repr=False, metadata=NOT_A_SETTING)

    def to_dict(self) -> dict:
        return settings_dict(self)

    @classmethod
    def from_dict(cls, d: dict) -> RunConfig:
        """A saved config (``to_dict``'s, a checkpoint's), less any retired setting."""
        cfg = cls()
        apply_overrides(cfg, without_retired(d))
        return cfg


PRESET_NOTES = {
    "paper": "every size the paper gives; for GPUs",
    "cpu": ("same topology; Transformer width 64 (8 heads of 8, feed-forward 64, controller "
            "output 128), FC layers 256/128, LSTMs 128 (so the position encoder is 256 wide); learning rate 1e-3 "
            "instead of 1e-4 and 16 batches of 64 per epoch, because an hour on 2 cores is ~1% "
            "of the paper's 43 GPU hours of updates"),
}


def preset(name: str) -> RunConfig:
    if name == "paper":
        return RunConfig(preset="paper")
    if name == "cpu":
        m = ModelConfig(enc_hidden=(256, 128), dec_hidden=(256, 128), tf_heads=8,
                        tf_head_dim=8, tf_ff=64, ctrl_out=128, lstm_hidden=128)
        t = TrainConfig(lr=1e-3, batch_size=64, batches_per_epoch=16, checkpoint_every=50)
        return RunConfig(preset="cpu", model=m, train=t)
    raise KeydanceError(f"unknown preset {name!r}; choose cpu or paper")


def apply_overrides(obj, updates: dict, path: str | os.PathLike | None = None) -> None:
    """Set dataclass fields from a nested dict of overrides.

    Unknown keys and values of the wrong type are refused in one line that names the key (and
    ``path``, the file they came from); an int is taken where a float is expected, a list where
    a tuple is.
    """
    try:
        _apply(obj, updates, "")
    except KeydanceError as err:
        raise KeydanceError(err.message, path) from None


def _apply(obj, updates: dict, where: str) -> None:
    hints = typing.get_type_hints(type(obj))
    names = {f.name for f in dataclasses.fields(obj) if f.metadata.get("setting", True)}
    for key, value in updates.items():
        name = f"{where}.{key}" if where else str(key)
        if key not in names:
            raise KeydanceError(f"unknown config key {name}")
        current = getattr(obj, key)
        if dataclasses.is_dataclass(current):
            if not isinstance(value, dict):
                raise KeydanceError(f"config {name} must be a table")
            _apply(current, value, name)
        else:
            setattr(obj, key, _typed(value, hints[key], name))


_KINDS = {bool: "true or false", int: "a whole number", float: "a number", str: "a string"}

_SIZE = Range(1, 16384, integer=True)  # a layer's width
_LENGTH = Range(1, 400, integer=True)  # a transition length, frames (synthesis takes 5..400)
_STEPS = Range(0, 10**9, integer=True)  # a step count (0 = off / unbounded, as the field says)
_EVERY = Range(1, 10**9, integer=True)
_WEIGHT = Range(0, 1e6)  # a loss weight
_UNIT = Range(0, 1e4)  # a loss unit, cm (0 = the field's default)
_SHARE = Range(0, 1)

#: The range of every numeric config field, by its dotted name (a list's items each, by its
#: name): a config file, or a run's saved config, holding a value outside it (or a NaN or
#: infinite one) is refused in one line naming the field and the range. The RMI baseline's
#: fields (keydance.baselines.rmi) and the transformer's (keydance.model.transformer) are here too.
#: A numeric field not listed must be finite.
CONFIG_RANGES: dict[str, Range] = {
    "model.enc_hidden": _SIZE, "model.dec_hidden": _SIZE, "model.tf_heads": Range(1, 256, integer=True),
    "model.tf_head_dim": Range(1, 4096, integer=True), "model.tf_ff": Range(1, 65536, integer=True),
    "model.tf_layers": Range(1, 64, integer=True), "model.ctrl_out": _SIZE,
    "model.window": Range(1, 101, integer=True), "model.lstm_hidden": _SIZE,
    "model.tta_max": Range(1, 10000, integer=True), "model.tta_basis": Range(0, 1e9, lo_open=True),
    "model.noise_sigma": Range(0, 100), "model.noise_t_zero": Range(0, 10000, integer=True),
    "model.noise_t_max": Range(0, 10000, integer=True),
    "model.d_model": _SIZE, "model.heads": Range(1, 256, integer=True), "model.layers": Range(1, 64, integer=True),
    "model.ff": Range(1, 65536, integer=True), "model.dropout": Range(0, 1, hi_open=True),
    "model.buckets": Range(4, 4096, integer=True), "model.max_distance": Range(2, 10000, integer=True),
    "loss.w_rec": _WEIGHT, "loss.w_con": _WEIGHT, "loss.w_root": _WEIGHT, "loss.w_key": _WEIGHT,
    "loss.w_vfac": _WEIGHT, "loss.w_pos": _WEIGHT, "loss.w_contacts": _WEIGHT,
    "loss.key_frames": Range(0, 400, integer=True), "loss.length_unit_cm": Range(0, 1e4, lo_open=True),
    "loss.vfac_unit": _UNIT, "loss.key_unit": _UNIT,
    "optim.betas": Range(0, 1, hi_open=True),
    "train.lr": Range(0, 10, lo_open=True), "train.batch_size": Range(1, 65536, integer=True),
    "train.min_len_start": _LENGTH, "train.max_len_start": _LENGTH,
    "train.max_len_growth": Range(0, 400, integer=True), "train.min_len_growth": Range(0, 400, integer=True),
    "train.min_len_every": _EVERY, "train.max_len_stop": _LENGTH, "train.batches_per_epoch": _STEPS,
    "train.steps": _STEPS, "train.warmup_steps": _STEPS, "train.lr_final": _SHARE, "train.decay_start": _STEPS,
    "train.window_stride": Range(1, 10000, integer=True), "train.ss_decay": _SHARE, "train.ss_min": _SHARE,
    "train.vfac_aug": _SHARE,
    "train.vfac_aug_scale": Range(0, 100, lo_open=True), "train.vfac_aug_arrival": Range(0, 1e4),
    "train.fast_share": _SHARE,
    "train.fast_top": Range(0, 1, lo_open=True), "train.val_lengths": _LENGTH,
    "train.val_stride": Range(1, 10**6, integer=True), "train.val_max_windows": Range(1, 10**7, integer=True),
    "train.val_every": _STEPS, "train.log_every": _EVERY, "train.checkpoint_every": _EVERY,
    "train.grad_clip": Range(0, 1e6), "train.seed": SEED,
}


def _check_range(value, name: str):
    """``value`` of config field ``name`` (an item of a list: ``name[i]``) against CONFIG_RANGES."""
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        return value
    key = name.split("[", 1)[0]
    rng = CONFIG_RANGES.get(key, Range())
    if not rng.contains(value):
        raise KeydanceError(f"config {rng.message(name, value)}")
    return value


def _typed(value, hint, name: str):
    """``value`` as a field of type ``hint`` (bool, int, float, str, optionals and tuples of them)."""
    origin, args = typing.get_origin(hint), typing.get_args(hint)
    if origin is tuple:
        if not isinstance(value, (list, tuple)):
            raise KeydanceError(f"config {name} must be a list, not {value!r}")
        kinds = args[:1] * len(value) if len(args) == 2 and args[1] is Ellipsis else args
        if len(kinds) != len(value):
            raise KeydanceError(f"config {name} must be a list of {len(kinds)} values, not {list(value)!r}")
        return tuple(_typed(v, k, f"{name}[{i}]") for i, (v, k) in enumerate(zip(value, kinds)))
    if origin in (types.UnionType, typing.Union):
        if value is None and type(None) in args:
            return None
        hint = next(a for a in args if a is not type(None))
    if hint not in _KINDS:
        return value
    number = isinstance(value, (int, float)) and not isinstance(value, bool)
    ok = {bool: isinstance(value, bool), int: number and isinstance(value, int), float: number,
          str: isinstance(value, str)}[hint]
    if not ok:
        raise KeydanceError(f"config {name} must be {_KINDS[hint]}, not {value!r}")
    return _check_range(float(value) if hint is float else value, name)


def read_overrides(config_file: str) -> dict:
    """The table of overrides in a TOML or JSON config file."""
    path = Path(config_file)
    try:
        text = path.read_text()
    except (FileNotFoundError, IsADirectoryError):
        raise KeydanceError("config file not found", path) from None
    if path.suffix == ".toml":
        import tomllib

        try:
            data = tomllib.loads(text)
        except tomllib.TOMLDecodeError as err:
            raise KeydanceError(f"not valid TOML ({err})", path) from None
    else:
        try:
            data = json.loads(text)
        except ValueError as err:
            raise KeydanceError(f"not valid JSON ({err})", path) from None
    if not isinstance(data, dict):
        raise KeydanceError("config file must hold a table of overrides", path)
    return data


def build_config(preset_name: str, config_file: str | None = None, ablation: str | None = None,
                 seed: int | None = None) -> RunConfig:
    cfg = preset(preset_name)
    if config_file:
        apply_overrides(cfg, read_overrides(config_file), config_file)
        cfg.source = str(config_file)
    if ablation:
        if ablation not in ABLATIONS:
            raise KeydanceError(f"unknown ablation {ablation!r}; choose from {', '.join(ABLATIONS)}")
        cfg.ablation = ablation
        if ablation == "no_key_loss":
            cfg.train.no_key_loss = True
        else:
            setattr(cfg.model, ablation, True)
    if seed is not None:
        cfg.train.seed = seed
    tc = cfg.train
    check_control_augmentation(tc.vfac_aug, tc.vfac_aug_scale, tc.vfac_aug_arrival, config_file,
                               teacher=tc.vfac_teacher)
    if not 0.0 <= tc.fast_share <= 1.0 or not 0.0 < tc.fast_top <= 1.0:
        raise KeydanceError(f"train.fast_share must be in 0..1 and train.fast_top in (0, 1], not {tc.fast_share} "
                            f"and {tc.fast_top}", config_file)
    if tc.min_len_start > tc.max_len_start:
        raise KeydanceError(f"train.min_len_start ({tc.min_len_start}) must be at most train.max_len_start "
                            f"({tc.max_len_start})", config_file)
    return cfg
