"""Robot-side runtime of an exported policy: NumPy only (no jax, flax, brax or mujoco on its import path).

    from op3mjx.deploy import Policy
    policy = Policy.load("POLICY_DIR")          # written by `python -m op3mjx.export`
    cmd = policy.act(window, current_gait, swing_flag)   # + gait_step=k if policy.observes_gait_step,
                                                         # + proprio=v if policy.observes_proprio
    publish(WalkingParam(**cmd.walking_param))  # /robotis/walking/set_params, at the swing apex

Once per gait step (half a gait period, 0.3 s), at the swing apex where the step starts (P1 = T/4 or
P3 = 3T/4; see `policy.timing`), call `act` with

  window        (128, 3) trunk accelerometer readings in m/s^2 (IMU frame, x/y/z; an upright robot at
                rest reads about (0, 0, +9.81)), one per 2.34375 ms over the gait step that just ended,
                oldest first;
  current_gait  the six policy parameters in force during that window: a (6,) array in SI units in
                `policy.names` order, a {name: value} mapping, the previous `GaitCommand` (its action
                is then used exactly), or None for the default gait (as at the start, after the
                march in place);
  swing_flag    +1 (or True) if the step about to start begins at P1 (left-foot swing apex, phase
                < T/2), -1 (or False) if at P3;
  gait_step     (keyword; only for a policy trained with `observe_gait_step`, see
                `policy.observes_gait_step`) the index k of the step about to start: 0 at the first
                `act` after the march in place, +1 per call;
  proprio       (keyword; only for a policy trained with `EnvConfig.proprio`, see `policy.observes_proprio`)
                the (20,) proprioception at the end of the window, `op3mjx.proprio.PROPRIO_NAMES` order:
                the gravity direction in the trunk (IMU) frame (3, unit, upright (0, 0, -1)), the gyro
                (3, rad/s, IMU frame), the 12 leg joint angles (rad; l_hip_yaw .. l_ank_roll, r_hip_yaw ..
                r_ank_roll, in the model's joint axes and signs) and the left/right foot contact (2, 1 or 0).
                On the robot: the IMU's orientation estimate through `op3mjx.proprio.gravity_in_trunk(np,
                quat_wxyz)` (or its gravity vector, normalised), its gyro, the joint encoders (in the
                model's signs) and foot contact switches or thresholded FSRs; in simulation a foot is in
                contact when its sole is within `op3mjx.proprio.CONTACT_HEIGHT` (1 cm) of the ground.

A policy with memory (`policy.memory_windows` K > 1) also sees the features of the K-1 windows before: pass
the previous `GaitCommand` as `current_gait` (it carries them in `history`), None at an episode's start.

It returns a `GaitCommand`: the deterministic action, the next six gait parameters in our units
(`values`, `params`), all 18 generator parameters (`gait`, SI), and the ROBOTIS op3_walking_module
WalkingParam message fields in that module's units (`walking_param`; the mapping is documented in
`op3mjx.walking_param`: m, rad, s; z_move_amplitude = foot_height, y_swap_amplitude =
swing_right_left, init_z_offset = z_offset, init_y_offset = y_offset, x_move_amplitude = x_move,
hip_pitch_offset in rad, y_move_amplitude = angle_move_amplitude = 0, arm_swing_gain in deg/mm).

The policy folder (`policy.json` + `weights.npz`) is validated on load; its schema and the errors are in
`op3mjx.policy_format`.
"""

from __future__ import annotations

import dataclasses
import math
import numbers
from pathlib import Path
from typing import Any, Mapping

import numpy as np

from op3mjx import preprocess, proprio as proprio_lib, walking_param
from op3mjx.policy_format import (ACTIVATIONS, FORMAT, ONNX_FILE, POLICY_FILE, SCHEMA_VERSION, WEIGHTS_FILE,
                                  PolicyFormatError, Spec, format_error, is_kind, read_spec, read_weights)

# the runtime's API; the folder's format names come from op3mjx.policy_format
__all__ = ["Policy", "GaitCommand", "PolicyFormatError", "FORMAT", "SCHEMA_VERSION", "POLICY_FILE", "WEIGHTS_FILE",
           "ONNX_FILE", "ACTIVATIONS"]


@dataclasses.dataclass(frozen=True)
class GaitCommand:
    """The policy's decision for the next gait step.

    action         (6,) deterministic action in [-1, 1] (tanh of the network's loc)
    values         (6,) the six policy parameters in SI units, `names` order
    names          POLICY_PARAM_NAMES order: swing_right_left, foot_height, z_offset, x_move,
                   y_offset, hip_pitch_offset
    gait           all 18 walking-generator parameters, SI (GaitParams field names)
    walking_param  ROBOTIS WalkingParam message fields in the module's units (`op3mjx.walking_param`)
    observation    the observation vector the network saw (after clipping, before normalisation)
    history        (K - 1, features) the feature history for the next `act` (a policy with memory_windows K;
                   passing this command as `current_gait` carries it), newest first; (0, features) for K = 1
    """

    action: np.ndarray
    values: np.ndarray
    names: tuple[str, ...]
    gait: dict[str, float]
    walking_param: dict[str, Any]
    observation: np.ndarray = dataclasses.field(repr=False)
    history: np.ndarray = dataclasses.field(repr=False, default_factory=lambda: np.zeros((0, 0), np.float32))

    @property
    def params(self) -> dict[str, float]:
        """The six policy parameters, {name: SI value}."""
        return {n: float(v) for n, v in zip(self.names, self.values)}

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready: action, params, gait, walking_param."""
        return {"action": [float(a) for a in self.action], "params": self.params, "gait": dict(self.gait),
                "walking_param": dict(self.walking_param)}


class Policy:
    """An exported policy: observation construction, normaliser, MLP and action-to-gait mapping in NumPy."""

    def __init__(self, spec: dict, weights: Mapping[str, np.ndarray], directory: Path | None = None):
        where = str(directory / POLICY_FILE) if directory is not None else POLICY_FILE
        wpath = str(directory / WEIGHTS_FILE) if directory is not None else WEIGHTS_FILE
        s = Spec(spec, where)
        self.directory = directory
        self.spec = spec

        fmt = s.get("format", str)
        if fmt != FORMAT:
            raise format_error(where, f"format is {fmt!r}, expected {FORMAT!r}")
        version = s.get("schema_version", int)
        if version != SCHEMA_VERSION:
            raise format_error(where, f"schema_version is {version}, this runtime reads version {SCHEMA_VERSION} "
                               "(re-export the policy with a matching op3mjx)")
        self.algo = s.get("algo", str)

        # Action mapping.
        self.action_size = s.get("action.size", int)
        names = s.get("action.names", list)
        if len(names) != self.action_size or not all(isinstance(n, str) for n in names):
            raise format_error(where, f"key 'action.names' must list {self.action_size} names")
        self.names = tuple(names)
        self.default = s.floats("action.default", self.action_size)
        self.lower = s.floats("action.lower", self.action_size)
        self.upper = s.floats("action.upper", self.action_size)
        rule = s.get("action.rule", str)
        if rule != "piecewise_linear":
            raise format_error(where, f"action.rule {rule!r} is not supported (only 'piecewise_linear')")
        if not np.all((self.lower <= self.default) & (self.default <= self.upper)):
            raise format_error(where, "action bounds must satisfy lower <= default <= upper for every parameter")
        base = s.get("gait.base", dict)
        if not all(is_kind(v, float) for v in base.values()):
            raise format_error(where, "key 'gait.base' must map gait parameter names to numbers")
        missing = [n for n in walking_param.GAIT_FIELDS + self.names if n not in base]
        if missing:
            raise format_error(where, f"key 'gait.base' lacks gait parameter(s) {sorted(set(missing))}")
        self.base_gait = {k: float(v) for k, v in base.items()}
        for name, d in zip(self.names, self.default):
            if abs(self.base_gait[name] - d) > 1e-6 * max(1.0, abs(d)):
                raise format_error(where, f"gait.base.{name} = {self.base_gait[name]} differs from its action.default {d}")

        # Timing.
        self.period_time = float(s.get("timing.period_time_s", float))
        self.dt = float(s.get("timing.physics_dt_s", float))
        self.steps_per_gait_step = s.get("timing.physics_steps_per_gait_step", int)
        if self.period_time <= 0 or self.dt <= 0 or self.steps_per_gait_step <= 0:
            raise format_error(where, "timing values must be positive")

        # Preprocessing and observation layout.
        pre_name = s.get("preprocessing.name", str)
        pre_params = s.get("preprocessing.params", dict)
        pre_params = {k: tuple(v) if isinstance(v, list) else v for k, v in pre_params.items()}
        try:
            self.preprocessor = preprocess.make_preprocessor(pre_name, **pre_params)
        except (ValueError, TypeError) as err:
            raise format_error(where, f"preprocessing {pre_name!r}: {err}") from None
        self.preprocessing = pre_name
        self.feature_size = self.preprocessor.output_size
        if s.get("preprocessing.output_size", int) != self.feature_size:
            raise format_error(where, f"preprocessing.output_size {spec['preprocessing']['output_size']} does not "
                               f"match {pre_name!r} with its params ({self.feature_size})")
        self.window_length = s.get("window.length", int)
        if getattr(self.preprocessor, "window_length", self.window_length) != self.window_length:
            raise format_error(where, "window.length does not match preprocessing.params.window_length")
        self.obs_size = s.get("observation.size", int)
        self.obs_clip = float(s.get("observation.clip", float))
        segments = s.get("observation.segments", list)
        named = {g.get("name"): g for g in segments if isinstance(g, dict)}
        self.observes_gait_step = "gait_step" in named
        self.episode_steps = None  # the gait_step segment's scale (op3mjx.env.gait_step_feature)
        self.memory_windows = 1  # windows whose features the observation holds (feature_history: K - 1 more)
        if "feature_history" in named:
            self.memory_windows = named["feature_history"].get("windows", 0) + 1
            if not (is_kind(self.memory_windows, int) and self.memory_windows >= 2):
                raise format_error(where, "observation segment feature_history needs a positive integer 'windows'")
        history = self.feature_size * (self.memory_windows - 1)
        expected = [("features", 0, self.feature_size)]
        if history:
            expected.append(("feature_history", self.feature_size, history))
        expected += [("previous_action", self.feature_size + history, self.action_size),
                     ("swing_flag", self.feature_size + history + self.action_size, 1)]
        if self.observes_gait_step:
            expected.append(("gait_step", self.feature_size + history + self.action_size + 1, 1))
            self.episode_steps = named["gait_step"].get("episode_steps")
            if not (is_kind(self.episode_steps, int) and self.episode_steps > 0):
                raise format_error(where, "observation segment gait_step needs a positive integer 'episode_steps'")
        self.observes_proprio = "proprio" in named  # the proprio segment: `act` needs proprio=(20,)
        if self.observes_proprio:
            expected.append(("proprio", sum(e[2] for e in expected), proprio_lib.PROPRIO_SIZE))
            if named["proprio"].get("names") != list(proprio_lib.PROPRIO_NAMES):
                raise format_error(where, f"observation segment proprio must name its entries "
                                   f"{list(proprio_lib.PROPRIO_NAMES)}")
        got = [(g.get("name"), g.get("offset"), g.get("size")) if isinstance(g, dict) else g for g in segments]
        if got != [tuple(e) for e in expected]:
            raise format_error(where, f"observation.segments {got} must be {expected}")
        total = expected[-1][1] + expected[-1][2]
        if self.obs_size != total:
            optional = (" + gait step 1" if self.observes_gait_step else "") \
                + (f" + proprio {proprio_lib.PROPRIO_SIZE}" if self.observes_proprio else "")
            raise format_error(where, f"observation.size {self.obs_size} != the segments' total {total} "
                               f"(features {self.feature_size} x {self.memory_windows} windows + previous action "
                               f"{self.action_size} + swing flag 1{optional})")

        # Network.
        if s.get("network.type", str) != "mlp":
            raise format_error(where, f"network.type {spec['network']['type']!r} is not supported (only 'mlp')")
        activation = s.get("network.activation", str)
        if activation not in ACTIVATIONS:
            raise format_error(where, f"network.activation {activation!r} is not one of {sorted(ACTIVATIONS)}")
        self.activation = activation
        if s.get("network.activate_final", bool):
            raise format_error(where, "network.activate_final must be false")
        input_size = s.get("network.input_size", int)
        hidden = s.get("network.hidden_sizes", list)
        output_size = s.get("network.output_size", int)
        if input_size != self.obs_size:
            raise format_error(where, f"network.input_size {input_size} != observation.size {self.obs_size}")
        if output_size != 2 * self.action_size:
            raise format_error(where, f"network.output_size {output_size} must be 2 x action.size (loc, scale)")
        if not all(is_kind(h, int) and h > 0 for h in hidden):
            raise format_error(where, "network.hidden_sizes must be positive integers")
        sizes = [input_size, *hidden, output_size]
        layers = s.get("network.layers", list)
        if len(layers) != len(sizes) - 1:
            raise format_error(where, f"network.layers has {len(layers)} entries, hidden_sizes {hidden} need "
                               f"{len(sizes) - 1}")
        if s.get("network.output.distribution", str) != "tanh_normal":
            raise format_error(where, "network.output.distribution must be 'tanh_normal'")
        self.layers = []
        for i, layer in enumerate(layers):
            if not isinstance(layer, dict) or not isinstance(layer.get("kernel"), str) \
                    or not isinstance(layer.get("bias"), str):
                raise format_error(where, f"network.layers[{i}] must name its 'kernel' and 'bias' arrays")
            kernel = self._array(weights, layer["kernel"], (sizes[i], sizes[i + 1]), wpath, f"network.layers[{i}]")
            bias = self._array(weights, layer["bias"], (sizes[i + 1],), wpath, f"network.layers[{i}]")
            self.layers.append((kernel, bias))
        self.hidden_sizes = tuple(hidden)

        norm = s.get("normalizer.type", str)
        if norm == "mean_std":
            self.mean = self._array(weights, s.get("normalizer.mean", str), (self.obs_size,), wpath, "normalizer")
            self.std = self._array(weights, s.get("normalizer.std", str), (self.obs_size,), wpath, "normalizer")
            if not np.all(self.std > 0):
                raise format_error(wpath, "normalizer std must be > 0 everywhere")
        elif norm == "identity":
            self.mean, self.std = np.zeros(self.obs_size), np.ones(self.obs_size)
        else:
            raise format_error(where, f"normalizer.type {norm!r} is not 'mean_std' or 'identity'")

    @staticmethod
    def _array(weights, key: str, shape: tuple, wpath: str, used_by: str) -> np.ndarray:
        if key not in weights:
            raise format_error(wpath, f"missing array '{key}' (named by policy.json {used_by})")
        arr = weights[key]
        if arr.shape != tuple(shape):
            raise format_error(wpath, f"array '{key}' has shape {arr.shape}, the architecture in policy.json "
                               f"needs {tuple(shape)}")
        if not np.issubdtype(arr.dtype, np.floating) or not np.all(np.isfinite(arr)):
            raise format_error(wpath, f"array '{key}' must be finite floats")
        return arr.astype(np.float64)

    # ----- loading -----
    @classmethod
    def load(cls, directory: str | Path) -> "Policy":
        """Reads and validates POLICY_DIR (policy.json + weights.npz)."""
        directory = Path(directory)
        spec = read_spec(directory)
        s = Spec(spec, str(directory / POLICY_FILE))
        # Check the version before anything else, so an old/new folder says so rather than "missing key".
        fmt, version = spec.get("format"), spec.get("schema_version")
        if fmt != FORMAT:
            raise format_error(s.where, f"format is {fmt!r}, expected {FORMAT!r}")
        if version != SCHEMA_VERSION:
            raise format_error(s.where, f"schema_version is {version!r}, this runtime reads version {SCHEMA_VERSION} "
                               "(re-export the policy with a matching op3mjx)")
        wfile = s.get("weights.file", str)
        sha = spec["weights"].get("sha256")
        if sha is not None and not isinstance(sha, str):
            raise format_error(s.where, "key 'weights.sha256' must be a string")
        if Path(wfile).name != wfile:
            raise format_error(s.where, f"weights.file {wfile!r} must be a file name inside the folder")
        weights = read_weights(directory / wfile, sha)
        return cls(spec, weights, directory)

    # ----- timing helper -----
    def swing_flag_for_phase(self, phase: float) -> float:
        """+1 if a step starting at `phase` (s, in [0, T)) starts in the first half (P1), else -1."""
        return 1.0 if math.fmod(phase, self.period_time) < 0.5 * self.period_time else -1.0

    # ----- the pieces -----
    def action_to_values(self, action) -> np.ndarray:
        """(..., 6) action -> the six gait parameters (SI), piecewise linear around the defaults."""
        a = np.clip(np.nan_to_num(np.asarray(action, np.float64)), -1.0, 1.0)
        return np.where(a >= 0, self.default + a * (self.upper - self.default),
                        self.default + a * (self.default - self.lower))

    def values_to_action(self, values) -> np.ndarray:
        """Inverse of `action_to_values` (values clipped into the bounds first)."""
        v = np.clip(np.asarray(values, np.float64), self.lower, self.upper)
        up, down = self.upper - self.default, self.default - self.lower
        with np.errstate(divide="ignore", invalid="ignore"):
            a = np.where(v >= self.default, np.where(up > 0, (v - self.default) / up, 0.0),
                         np.where(down > 0, (v - self.default) / down, 0.0))
        return np.clip(a, -1.0, 1.0)

    def _previous_action(self, current_gait) -> np.ndarray:
        if current_gait is None:
            return np.zeros(self.action_size)
        if isinstance(current_gait, GaitCommand):
            return np.asarray(current_gait.action, np.float64)
        if isinstance(current_gait, Mapping):
            missing = [n for n in self.names if n not in current_gait]
            if missing:
                raise ValueError(f"current_gait is missing {missing}")
            current_gait = [current_gait[n] for n in self.names]
        values = np.asarray(current_gait, np.float64)
        if values.shape != (self.action_size,):
            raise ValueError(f"current_gait must have shape ({self.action_size},) ({', '.join(self.names)}), "
                             f"got {values.shape}")
        return self.values_to_action(values)

    @staticmethod
    def _swing_flag(swing_flag) -> float:
        if isinstance(swing_flag, (bool, np.bool_)):
            return 1.0 if swing_flag else -1.0
        if isinstance(swing_flag, numbers.Real) and float(swing_flag) in (1.0, -1.0):
            return float(swing_flag)
        raise ValueError(f"swing_flag must be +1/-1 or True/False, got {swing_flag!r}")

    def _gait_step_entry(self, gait_step) -> list[float]:
        """[] for a policy without the gait_step segment, else [2 k / episode_steps - 1]."""
        if not self.observes_gait_step:
            if gait_step is not None:
                raise ValueError("this policy does not observe the gait step; drop gait_step")
            return []
        if not (is_kind(gait_step, int) and gait_step >= 0):
            raise ValueError(f"this policy observes the gait step: pass gait_step=k (an int >= 0, 0 at the first "
                             f"act), got {gait_step!r}")
        return [2.0 * gait_step / self.episode_steps - 1.0]

    def _proprio_entries(self, proprio) -> np.ndarray:
        """(0,) for a policy without the proprio segment, else the (20,) proprio vector as float32."""
        if not self.observes_proprio:
            if proprio is not None:
                raise ValueError("this policy does not observe proprioception; drop proprio")
            return np.zeros(0, np.float32)
        size = proprio_lib.PROPRIO_SIZE
        if proprio is None:
            raise ValueError(f"this policy observes proprioception: pass proprio, a ({size},) vector in "
                             f"op3mjx.proprio.PROPRIO_NAMES order (see op3mjx.deploy)")
        values = np.asarray(proprio, np.float32)
        if values.shape != (size,):
            raise ValueError(f"proprio must have shape ({size},) (op3mjx.proprio.PROPRIO_NAMES), got {values.shape}")
        return values

    def empty_history(self) -> np.ndarray:
        """(K - 1, features) zeros: the feature history before the first window of an episode."""
        return np.zeros((self.memory_windows - 1, self.feature_size), np.float32)

    def observation(self, window, previous_action=None, swing_flag=1.0, gait_step=None,
                    history=None, proprio=None) -> np.ndarray:
        """The env's observation: preprocess(window) [++ history, the K-1 earlier windows' features, newest
        first; None: zeros] ++ clip(previous_action) ++ swing flag [++ gait step entry] [++ proprio (20,)],
        clipped."""
        window = np.asarray(window, np.float32)
        if window.shape != (self.window_length, preprocess.NUM_AXES):
            raise ValueError(f"window must have shape ({self.window_length}, {preprocess.NUM_AXES}) "
                             f"(m/s^2), got {window.shape}")
        prev = np.zeros(self.action_size) if previous_action is None else np.asarray(previous_action, np.float64)
        if prev.shape != (self.action_size,):
            raise ValueError(f"previous_action must have shape ({self.action_size},), got {prev.shape}")
        prev = np.clip(np.nan_to_num(prev), -1.0, 1.0).astype(np.float32)
        features = np.asarray(self.preprocessor(window), np.float32)
        history = self.empty_history() if history is None else np.asarray(history, np.float32)
        if history.shape != (self.memory_windows - 1, self.feature_size):
            raise ValueError(f"history must have shape ({self.memory_windows - 1}, {self.feature_size}), "
                             f"got {history.shape}")
        obs = np.concatenate([features, history.reshape(-1), prev, np.array([self._swing_flag(swing_flag)]
                                                      + self._gait_step_entry(gait_step), np.float32),
                              self._proprio_entries(proprio)])
        obs = np.where(np.isfinite(obs), obs, 0.0)
        return np.clip(obs, -self.obs_clip, self.obs_clip).astype(np.float32)

    def network_output(self, obs) -> np.ndarray:
        """(..., obs_size) -> (..., 2A): loc then pre-softplus scale (float64)."""
        h = np.asarray(obs, np.float64)
        if h.shape[-1:] != (self.obs_size,):
            raise ValueError(f"observation must have last dimension {self.obs_size}, got shape {h.shape}")
        h = (h - self.mean) / self.std
        act = ACTIVATIONS[self.activation]
        for i, (kernel, bias) in enumerate(self.layers):
            h = h @ kernel + bias
            if i < len(self.layers) - 1:
                h = act(h)
        return h

    def action(self, obs) -> np.ndarray:
        """Deterministic action tanh(loc) for (..., obs_size) observations."""
        return np.tanh(self.network_output(obs)[..., :self.action_size])

    def command(self, action, observation=None) -> GaitCommand:
        """GaitCommand for a (6,) action."""
        action = np.clip(np.nan_to_num(np.asarray(action, np.float64)), -1.0, 1.0)
        values = self.action_to_values(action)
        gait = dict(self.base_gait)
        gait.update({n: float(v) for n, v in zip(self.names, values)})
        history = self.empty_history()
        if observation is not None and len(history):  # the features this observation held, for the next one
            features = np.asarray(observation[:self.feature_size * self.memory_windows], np.float32)
            history = features.reshape(self.memory_windows, self.feature_size)[:-1]
        return GaitCommand(action=action, values=values, names=self.names, gait=gait,
                           walking_param=walking_param.from_gait(gait),
                           observation=np.zeros(0, np.float32) if observation is None else observation,
                           history=history)

    def act(self, window, current_gait=None, swing_flag=1.0, *, previous_action=None,
            gait_step=None, proprio=None) -> GaitCommand:
        """The next gait step's parameters from the last step's accelerometer window (see module docs).

        `previous_action` (6,), if given, replaces `current_gait` (the action itself, not its values);
        `gait_step` is required exactly when `observes_gait_step`, `proprio` (20,) exactly when
        `observes_proprio`.
        """
        prev = np.asarray(previous_action, np.float64) if previous_action is not None \
            else self._previous_action(current_gait)
        history = current_gait.history if isinstance(current_gait, GaitCommand) else None
        obs = self.observation(window, prev, swing_flag, gait_step, history, proprio)
        return self.command(self.action(obs), obs)

    def default_command(self) -> GaitCommand:
        """The default gait (action 0), e.g. to publish before the first `act`."""
        return self.command(np.zeros(self.action_size))

    @property
    def timing(self) -> dict:
        return dict(self.spec["timing"])

    def __repr__(self) -> str:
        return (f"Policy({self.directory}, algo={self.algo!r}, preprocessing={self.preprocessing!r}, "
                f"obs={self.obs_size}, hidden={list(self.hidden_sizes)}, activation={self.activation!r})")
