"""What an identification found, as a table and as a rig TOML with its provenance."""

from __future__ import annotations

import re

from rigctl.identify.fit import FitResult

NOISE_KEYS = ("dp_noise_pa", "omega_m_noise_rad_per_s")


def table(result: FitResult) -> str:
    """One line a parameter: prior, estimate, change, 95 % interval, verdict."""
    lines = [f"{'parameter':20s} {'prior':>11s} {'estimate':>11s} {'change':>8s} "
             f"{'95 % CI':>9s}  verdict"]  # fmt: skip
    for e in result.estimates:
        change = f"{(e.value / e.prior - 1) * 100:+.1f} %" if e.prior else "-"
        ci = f"±{e.ci95_rel * 100:.2f} %" if e.ci95_rel < 1e3 else "unbounded"
        lines.append(f"{e.name:20s} {e.prior:11.4g} {e.value:11.4g} {change:>8s} {ci:>9s}  "
                     f"{e.verdict}")  # fmt: skip
    lines.append(f"residual rms: Δp {result.dp_residual_rms_pa:.4g} Pa, ω_M "
                 f"{result.omega_m_residual_rms_rad_per_s:.4g} rad/s over {result.samples} "
                 f"samples ({result.evaluations} model evaluations)")  # fmt: skip
    lines.append(f"least identifiable direction: {result.weakest}")
    return "\n".join(lines)


def rig_toml(result: FitResult, prior_text: str, provenance: list[str]) -> str:
    """The prior rig TOML with every identified or uncertain value replaced, a comment
    beside it (its interval), the sensor noise from the residuals, and a header saying
    where the numbers come from. Keys not identifiable keep the prior's value."""
    text = prior_text
    for e in result.estimates:
        if e.verdict == "not identifiable":
            note = "not identifiable from this experiment: the prior value is kept"
            value = None
        else:
            note = f"{e.verdict} by rigctl identify, ±{e.ci95_rel * 100:.2f} % (95 %)"
            value = e.value
        text = _set(text, e.name, value, note)
    for key, value in zip(NOISE_KEYS, (result.dp_noise_pa, result.omega_m_noise_rad_per_s),
                          strict=True):  # fmt: skip
        text = _set(text, key, value, "from the identification's residuals")
    head = "".join(f"# {line}\n" for line in provenance)
    return head + "#\n" + text


def _set(text: str, key: str, value: float | None, note: str) -> str:
    pattern = re.compile(rf"^({re.escape(key)}\s*=\s*)([^#\n]*?)(\s*#.*)?$", re.MULTILINE)
    match = pattern.search(text)
    if match is None:
        raise ValueError(f"the prior rig TOML has no line '{key} = ...'")
    shown = match.group(2) if value is None else f"{value:.6g}"
    return text[: match.start()] + f"{match.group(1)}{shown}  # {note}" + text[match.end() :]
