"""Measured targets of a calibration: a response, its measured mean and (optionally) its sd.

``tdem calibrate --target`` takes ``62.92`` (the first response of the
studies, no sd) or ``rupture_force_N=62.92+-8.70`` (a named response with
the measured sd; ``±`` also works). With an sd, the Derringer-Suich target
desirability of that response is 1 at the mean and falls linearly to 0 at
mean +- 2 sd, about the range of 95 % of the measured specimens: a model
inside it is as good as a stalk from the sample. Without one, the limits
are the smallest and largest observed responses (Design-Expert's default).
"""
from __future__ import annotations

import math
import re
from dataclasses import dataclass
from typing import List, Optional, Sequence, Tuple

from tdem.errors import DataError

SD_SPAN = 2.0      # desirability reaches 0 at mean +- SD_SPAN sd
_NAME_RE = re.compile(r"^[A-Za-z_][A-Za-z0-9_]*$")


@dataclass(frozen=True)
class Target:
    response: str
    value: float
    sd: Optional[float] = None

    def limits(self, observed: Sequence[float] = ()) -> Tuple[float, float]:
        """(lo, hi) where the desirability of this response reaches 0."""
        if self.sd is not None:
            return self.value - SD_SPAN * self.sd, self.value + SD_SPAN * self.sd
        obs = [float(v) for v in observed if v is not None and math.isfinite(float(v))]
        lo = min(obs + [self.value])
        hi = max(obs + [self.value])
        return lo, hi

    def text(self, unit: str) -> str:
        u = f" {unit}" if unit not in ("", "-") else ""
        return f"{self.response} = {self.value:g}{u}" + (f" ± {self.sd:g}{u}" if self.sd is not None else "")

    def as_dict(self) -> dict:
        return {"response": self.response, "value": self.value, "sd": self.sd}


def _number(text: str, what: str, given: str) -> float:
    try:
        v = float(text)
    except ValueError:
        raise DataError(f"--target {given!r}: {what} {text.strip()!r} is not a number; "
                        f"write e.g. 62.92 or rupture_force_N=62.92+-8.70") from None
    if not math.isfinite(v):
        raise DataError(f"--target {given!r}: {what} must be finite")
    return v


def parse_target(text: str, default_response: str) -> Target:
    """'62.92' -> the default response; 'NAME=MEAN' or 'NAME=MEAN+-SD' (also '±')."""
    given = str(text)
    name, value = default_response, given
    if "=" in given:
        name, value = (s.strip() for s in given.split("=", 1))
        if not _NAME_RE.match(name):
            raise DataError(f"--target {given!r}: {name!r} is not a response name such as rupture_force_N")
    value = value.replace("±", "+-")
    sd = None
    if "+-" in value:
        value, sd_text = value.split("+-", 1)
        sd = _number(sd_text, "sd", given)
        if not sd > 0:
            raise DataError(f"--target {given!r}: the sd must be > 0 (or leave it out)")
    return Target(name, _number(value, "value", given), sd)


def parse_targets(texts: Sequence[str], responses: Sequence[str]) -> List[Target]:
    """Targets in the order given; each names a response the studies model; no response twice."""
    if not texts:
        raise DataError("give at least one --target, e.g. --target rupture_force_N=62.92+-8.70")
    targets = [parse_target(t, responses[0]) for t in texts]
    seen = set()
    for t in targets:
        if t.response not in responses:
            raise DataError(f"--target {t.response}: the studies model {', '.join(responses)}; "
                            f"name one of them, or add it to [study] responses")
        if t.response in seen:
            raise DataError(f"--target {t.response} is given twice; give each response once")
        seen.add(t.response)
    return targets
