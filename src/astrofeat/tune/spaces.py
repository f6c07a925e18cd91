"""Search spaces as data (sec. III-E-3, V-A, Tables 4-6).

A search space is a list of :class:`ParameterSpec`, one per table row: the parameter's ``name``
(as the trial config sees it), the train-config ``key`` it overrides, its ``type`` and two ranges:

- ``log``  log-uniform float, ``initial: [a, b]``, ``range: [lo, hi]`` with ``0 < lo``;
- ``uni``  uniform float, same shapes;
- ``int``  uniform integer, bounds inclusive;
- ``cat``  categorical, ``range`` = all choices, ``initial`` = the choices drawn for the first trials.

``initial`` is what the first ten trials are drawn from ("Initial" column: ranges centred on the values
found in preliminary tests); ``range`` is the full search space ("Range" column). A categorical
choice may set several train keys at once (``choice_overrides``), e.g. ``synth`` adding a dataset.

The GP surrogate works in the unit cube (sec. III-E-2): log-uniform parameters in log space,
integers as they are, categoricals label-encoded by their position in ``range``; :meth:`SearchSpace.normalise`
and :meth:`SearchSpace.denormalise` are that map and its inverse.
"""
from __future__ import annotations

import math
import re
from dataclasses import dataclass, field
from typing import Any, List, Mapping, Sequence

import numpy as np

TYPES = ("log", "uni", "int", "cat")
_NAME = re.compile(r"^[A-Za-z_][A-Za-z0-9_]*$")
_KEY = re.compile(r"^[A-Za-z_][A-Za-z0-9_]*(\.[A-Za-z_][A-Za-z0-9_]*)*$")


@dataclass
class ParameterSpec:
    """One searched hyperparameter (one row of Tables 4-6).

    name: identifier used in trial configs and results (``rho_fp``, ``lambda_g_st``).
    key: the train-config key it overrides (``loss.config.alpha``); empty only for a categorical whose
        choices all have ``choice_overrides``.
    type: log, uni, int or cat. initial / range: see the module docstring.
    group: the table's group column (loss, opt, data, model). label: how the paper writes the name.
    choice_overrides: for ``cat`` only, ``{str(choice): [dot-list overrides]}`` applied instead of
        ``key=choice`` when that choice is drawn (entries for choices not in ``range`` are ignored).
    """

    name: str = ""
    key: str = ""
    type: str = "uni"
    initial: List[Any] = field(default_factory=list)
    range: List[Any] = field(default_factory=list)
    group: str = ""
    label: str = ""
    choice_overrides: Any = None  # a mapping; typed Any so YAML may add keys (OmegaConf struct mode)

    # ------------------------------------------------------------------ checks

    def check(self, where: str = "space") -> "ParameterSpec":
        """Raise ``ValueError`` naming ``where`` and the parameter if the spec is inconsistent."""
        at = f"{where}: parameter {self.name!r}"
        self.choice_overrides = _overrides_map(self.choice_overrides, at)
        if not _NAME.match(self.name or ""):
            raise ValueError(f"{where}: parameter name {self.name!r} must be an identifier (letters, digits, _)")
        if self.type not in TYPES:
            raise ValueError(f"{at}: type {self.type!r} is not one of {TYPES}")
        if self.key and not _KEY.match(self.key):
            raise ValueError(f"{at}: key {self.key!r} is not a dotted config key (e.g. loss.config.alpha)")
        if self.type == "cat":
            self._check_cat(at)
        else:
            self._check_numeric(at)
        if self.choice_overrides and self.type != "cat":
            raise ValueError(f"{at}: choice_overrides is only for categorical parameters")
        return self

    def _check_numeric(self, at: str) -> None:
        for what in ("initial", "range"):
            v = getattr(self, what)
            if len(v) != 2 or not all(isinstance(x, (int, float)) and not isinstance(x, bool) for x in v):
                raise ValueError(f"{at}: {what} must be [low, high] numbers, got {v}")
            if not (math.isfinite(v[0]) and math.isfinite(v[1]) and v[0] <= v[1]):
                raise ValueError(f"{at}: {what} must have finite low <= high, got {v}")
        lo, hi = self.range
        if lo >= hi:
            raise ValueError(f"{at}: range must have low < high, got {self.range}")
        a, b = self.initial
        if not (lo <= a <= b <= hi):
            raise ValueError(f"{at}: initial {self.initial} lies outside range {self.range}")
        if self.type == "log" and lo <= 0:
            raise ValueError(f"{at}: a log-uniform range needs low > 0, got {self.range}")
        if self.type == "int" and not all(float(x).is_integer() for x in (*self.initial, *self.range)):
            raise ValueError(f"{at}: integer bounds must be whole numbers, got initial {self.initial}, "
                             f"range {self.range}")
        if not self.key:
            raise ValueError(f"{at}: key (the train-config key it overrides) is missing")

    def _check_cat(self, at: str) -> None:
        choices = list(self.range)
        if not choices:
            raise ValueError(f"{at}: a categorical range needs at least one choice")
        if not all(c is None or isinstance(c, (bool, int, float, str)) for c in choices):
            raise ValueError(f"{at}: choices must be scalars (bool, int, float, str), got {choices}")
        if len({_choice_id(c) for c in choices}) != len(choices):
            raise ValueError(f"{at}: range has repeated choices {choices}")
        if not self.initial:
            raise ValueError(f"{at}: initial must name at least one choice")
        ids = {_choice_id(c) for c in choices}
        for c in self.initial:
            if _choice_id(c) not in ids:
                raise ValueError(f"{at}: initial choice {c!r} is not in range {choices}")
        if self.choice_overrides:
            # entries for choices left out of the range are ignored (a range narrowed by an override)
            names = {str(c).lower() if isinstance(c, bool) else str(c) for c in choices}
            if not self.key and not names <= set(self.choice_overrides):
                raise ValueError(f"{at}: without a key every choice needs choice_overrides; "
                                 f"{sorted(names - set(self.choice_overrides))} have none")
        elif not self.key:
            raise ValueError(f"{at}: key (the train-config key it overrides) is missing")

    # ------------------------------------------------------------------ values

    @property
    def choices(self) -> list:
        return list(self.range)

    @property
    def display(self) -> str:
        return self.label or self.name

    def sample_initial(self, rng: np.random.Generator) -> Any:
        """One value drawn from the ``initial`` range (log-uniformly for ``log``)."""
        if self.type == "cat":
            return self.initial[int(rng.integers(len(self.initial)))]
        a, b = self.initial
        if self.type == "int":
            return int(rng.integers(int(a), int(b) + 1))
        if self.type == "log":
            return float(math.exp(rng.uniform(math.log(a), math.log(b))))
        return float(rng.uniform(a, b))

    def coerce(self, value: Any) -> Any:
        """``value`` as this parameter's Python type (int for ``int``, the matching choice for ``cat``);
        raises ``ValueError`` if it is outside the full range."""
        if self.type == "cat":
            for c in self.choices:
                if _choice_id(c) == _choice_id(value) or (isinstance(value, str) and str(c).lower() == value.lower()):
                    return c
            raise ValueError(f"parameter {self.name!r}: {value!r} is not one of {self.choices}")
        v = float(value)
        lo, hi = self.range
        if not (lo - 1e-12 * abs(hi - lo) <= v <= hi + 1e-12 * abs(hi - lo)):
            raise ValueError(f"parameter {self.name!r}: {value!r} is outside range {self.range}")
        return int(round(v)) if self.type == "int" else min(max(v, float(lo)), float(hi))

    def to_unit(self, value: Any) -> float:
        """Position of ``value`` in [0, 1] (log space for ``log``, label index for ``cat``)."""
        if self.type == "cat":
            n = len(self.choices)
            return 0.0 if n == 1 else self.choices.index(self.coerce(value)) / (n - 1)
        lo, hi, v = float(self.range[0]), float(self.range[1]), float(value)
        if self.type == "log":
            lo, hi, v = math.log(lo), math.log(hi), math.log(v)
        return (v - lo) / (hi - lo)

    def from_unit(self, u: float) -> Any:
        """Inverse of :meth:`to_unit`; integers and categoricals are rounded to the nearest value."""
        u = min(max(float(u), 0.0), 1.0)
        if self.type == "cat":
            return self.choices[int(round(u * (len(self.choices) - 1)))]
        lo, hi = float(self.range[0]), float(self.range[1])
        if self.type == "log":
            return float(math.exp(math.log(lo) + u * (math.log(hi) - math.log(lo))))
        v = lo + u * (hi - lo)
        return int(round(v)) if self.type == "int" else float(v)

    def unit_grid(self) -> np.ndarray | None:
        """The unit-cube positions a discrete parameter can take (None for continuous ones)."""
        if self.type == "cat":
            n = len(self.choices)
            return np.zeros(1) if n == 1 else np.arange(n) / (n - 1)
        if self.type == "int":
            lo, hi = int(self.range[0]), int(self.range[1])
            return (np.arange(lo, hi + 1) - lo) / (hi - lo)
        return None

    def overrides(self, value: Any) -> list[str]:
        """Dot-list train-config overrides that set this parameter to ``value``."""
        value = self.coerce(value)
        if self.type == "cat" and self.choice_overrides:
            name = str(value).lower() if isinstance(value, bool) else str(value)
            if name in self.choice_overrides:
                return list(self.choice_overrides[name])
        return [f"{self.key}={format_value(value)}"]

    def describe_initial(self) -> str:
        return _describe(self, self.initial)

    def describe_range(self) -> str:
        return _describe(self, self.range)


def _overrides_map(value: Any, at: str) -> dict[str, list[str]]:
    if value is None:
        return {}
    if not isinstance(value, Mapping):
        raise ValueError(f"{at}: choice_overrides must map choices to lists of overrides, got {value!r}")
    out = {}
    for k, v in value.items():
        if isinstance(v, str) or not all(isinstance(o, str) and "=" in o for o in (v or [])):
            raise ValueError(f"{at}: choice_overrides[{k!r}] must be a list of key=value overrides, got {v!r}")
        out[str(k).lower() if isinstance(k, bool) else str(k)] = list(v or [])
    return out


def _choice_id(c: Any) -> tuple:
    # True == 1 in Python; keep bools and numbers apart when checking choices
    return (type(c).__name__ if isinstance(c, bool) else "num" if isinstance(c, (int, float)) else type(c).__name__, c)


def format_value(v: Any) -> str:
    """A value as a dot-list override string (``true``, ``1e-08``, ``mn2``)."""
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, float):
        return repr(v)
    return str(v)


def format_number(v: Any) -> str:
    """Compact display of a table value: 3 significant digits, exponent form for small magnitudes."""
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, (int, np.integer)):
        return str(int(v))
    if isinstance(v, (float, np.floating)):
        v = float(v)
        if v == 0:
            return "0"
        if abs(v) < 1e-2 or abs(v) >= 1e4:
            m, e = f"{v:.2e}".split("e")
            m = m.rstrip("0").rstrip(".")
            return f"{m}e{int(e)}"
        return f"{v:.3g}"
    return str(v)


def _describe(spec: ParameterSpec, values: Sequence) -> str:
    if spec.type == "cat":
        vals = [format_number(v) for v in values]
        return vals[0] if len(vals) == 1 else "{" + ", ".join(vals) + "}"
    a, b = values
    if spec.type == "int":
        a, b = int(a), int(b)
    return format_number(a) if a == b else f"{format_number(a)}–{format_number(b)}"


class SearchSpace:
    """An ordered list of :class:`ParameterSpec` with the maps the searcher and the report need."""

    def __init__(self, params: Sequence[ParameterSpec], where: str = "space"):
        self.params = [p.check(where) for p in params]
        if not self.params:
            raise ValueError(f"{where}: the search space has no parameters")
        names = [p.name for p in self.params]
        dup = sorted({n for n in names if names.count(n) > 1})
        if dup:
            raise ValueError(f"{where}: parameter names repeated: {dup}")
        keys = [p.key for p in self.params if p.key]
        dup = sorted({k for k in keys if keys.count(k) > 1})
        if dup:
            raise ValueError(f"{where}: train keys overridden by more than one parameter: {dup}")

    def __len__(self) -> int:
        return len(self.params)

    def __iter__(self):
        return iter(self.params)

    @property
    def names(self) -> list[str]:
        return [p.name for p in self.params]

    def __getitem__(self, name: str) -> ParameterSpec:
        for p in self.params:
            if p.name == name:
                return p
        raise KeyError(f"no parameter {name!r} in the search space ({self.names})")

    def coerce(self, point: Mapping[str, Any]) -> dict[str, Any]:
        """``point`` with every parameter present and typed; raises ``ValueError`` otherwise."""
        missing = [n for n in self.names if n not in point]
        if missing:
            raise ValueError(f"point {dict(point)} lacks parameters {missing}")
        return {p.name: p.coerce(point[p.name]) for p in self.params}

    def initial_points(self, n: int, seed: int) -> list[dict[str, Any]]:
        """``n`` points drawn from the initial ranges (the first trials of a search, sec. V-A)."""
        rng = np.random.default_rng(seed)
        return [{p.name: p.sample_initial(rng) for p in self.params} for _ in range(n)]

    def overrides(self, point: Mapping[str, Any]) -> list[str]:
        """The train-config dot-list overrides of one point."""
        point = self.coerce(point)
        return [o for p in self.params for o in p.overrides(point[p.name])]

    def normalise(self, points: Sequence[Mapping[str, Any]]) -> np.ndarray:
        """(N, D) unit-cube coordinates of ``points`` (D = number of parameters)."""
        return np.array([[p.to_unit(pt[p.name]) for p in self.params] for pt in points], float).reshape(-1, len(self))

    def denormalise(self, u: np.ndarray) -> list[dict[str, Any]]:
        """Points of (N, D) unit-cube coordinates ``u`` (integers and choices rounded)."""
        u = np.atleast_2d(np.asarray(u, float))
        return [{p.name: p.from_unit(row[j]) for j, p in enumerate(self.params)} for row in u]

    def snap(self, u: np.ndarray) -> np.ndarray:
        """(N, D) ``u`` with discrete coordinates moved to the nearest value a point can take."""
        u = np.array(u, float, copy=True)
        for j, p in enumerate(self.params):
            grid = p.unit_grid()
            if grid is not None:
                u[:, j] = grid[np.abs(u[:, j, None] - grid[None]).argmin(1)]
        return np.clip(u, 0.0, 1.0)

    def optuna_distributions(self) -> dict:
        """The full ranges as Optuna distributions (for ``OptunaSearch``)."""
        from optuna.distributions import CategoricalDistribution, FloatDistribution, IntDistribution

        out = {}
        for p in self.params:
            if p.type == "cat":
                out[p.name] = CategoricalDistribution(p.choices)
            elif p.type == "int":
                out[p.name] = IntDistribution(int(p.range[0]), int(p.range[1]))
            else:
                out[p.name] = FloatDistribution(float(p.range[0]), float(p.range[1]), log=p.type == "log")
        return out


__all__ = ["ParameterSpec", "SearchSpace", "TYPES", "format_value", "format_number"]
