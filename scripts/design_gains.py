#!/usr/bin/env python3
"""Design the upper layer's gains (config/controller.toml [mpc]) by discrete LQR.

The MPC chooses the torque by inverse dynamics so that the pitch acceleration follows
theta''_des = -(k_pitch theta + k_rate theta' + k_speed x'). In those coordinates the
linearised vehicle is  theta'' = v,  x'' = a theta + c v  (a, c from the model of
config/vehicle.toml), a plant the LQR can shape directly. The weights are the sizes we
accept for each quantity (Bryson's rule). Prints the gains and
the delay margin: how many samples of unmodelled input delay the loop takes.

For another sample rate (``--rate``; default vehicle.toml's) it also gives the estimator's
and TDC's per-sample filter weights that keep controller.toml's time constants, and
``--write SCENARIO`` puts the rate, the gains and the weights into that scenario's [set]
table (docs/scenarios.md), so controller.toml stays their one home at its own rate:

    python scripts/design_gains.py --rate 500 --write config/scenarios/fast-500.toml
"""

from __future__ import annotations

import argparse
import re
from pathlib import Path

import numpy as np
import scipy.linalg as sl

from hil_bench.config import ConfigError, RunConfig, load_run
from hil_bench.plant.dynamics import linearise
from hil_bench.plant.plant import PlantParams
from hil_bench.rundir import write_text


def design(theta_max: float, rate_max: float, speed_max: float, accel_max: float,
           period: float = 0.01) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    a_lin, b_lin = linearise(PlantParams.from_run(load_run("paper-nodelay")).mech)
    a_lin, b_lin = np.array(a_lin), np.array(b_lin)
    a = a_lin[2, 1] - b_lin[2] * a_lin[3, 1] / b_lin[3]
    c = b_lin[2] / b_lin[3]
    az = np.array([[0.0, 1.0, 0.0], [0.0, 0.0, 0.0], [a, 0.0, 0.0]])  # z = [th, th', x']
    bz = np.array([[0.0], [1.0], [c]])
    blk = sl.expm(np.block([[az, bz], [np.zeros((1, 4))]]) * period)
    ad, bd = blk[:3, :3], blk[:3, 3:]
    q = np.diag([1 / theta_max**2, 1 / rate_max**2, 1 / speed_max**2])
    r = np.array([[1 / accel_max**2]])
    p = sl.solve_discrete_are(ad, bd, q, r)
    k = np.linalg.solve(r + bd.T @ p @ bd, bd.T @ p @ ad)
    return k.ravel(), ad, bd


def radius_with_delay(k: np.ndarray, ad: np.ndarray, bd: np.ndarray, delay: int) -> float:
    """Largest closed-loop pole magnitude when the command acts `delay` samples late."""
    n = 3 + delay
    acl = np.zeros((n, n))
    if delay == 0:
        acl[:3, :3] = ad - bd @ k[None, :]
    else:
        acl[:3, :3] = ad
        acl[:3, n - 1] = bd[:, 0]
        acl[3, :3] = -k
        for i in range(1, delay):
            acl[3 + i, 2 + i] = 1.0
    return float(max(abs(np.linalg.eigvals(acl))))


def filter_weights(base: RunConfig, rate_hz: float) -> dict[str, float]:
    """controller.toml's per-sample low-pass weights (the newest sample's share, set for
    vehicle.toml's rate) for ``rate_hz`` with the same time constants:
    1 - a' = (1 - a)^(rate / rate')."""
    ratio = base.vehicle.sampling.rate_hz / rate_hz
    cs = base.controller
    return {key: 1.0 - (1.0 - a) ** ratio for key, a in
            (("estimator.speed_alpha", cs.estimator.speed_alpha), ("tdc.alpha", cs.tdc.alpha))}


def set_values(rate_hz: float, k: np.ndarray, base: RunConfig) -> dict[str, float]:
    """The [set] values for ``rate_hz``: the rate, the gains, the filter weights."""
    gains = dict(zip(("mpc.k_pitch", "mpc.k_rate", "mpc.k_speed"), k.tolist(), strict=True))
    return {"sampling.rate_hz": rate_hz, **gains, **filter_weights(base, rate_hz)}


def _set_line(key: str, value: float, old: str = "") -> str:
    """``"key" = value``, keeping the old line's comment."""
    comment = old.partition("#")[2].rstrip()
    text = f'"{key}" = {value:.4g}' if key != "sampling.rate_hz" else f'"{key}" = {value!r}'
    return f"{text}  # {comment.strip()}" if comment else text


def with_set(text: str, values: dict[str, float]) -> str:
    """The scenario file ``text`` with ``values`` in its [set] table: a key's line replaced
    (its comment kept), new keys at the end of the table, the table added if missing."""
    lines = text.splitlines()
    start = next((i for i, ln in enumerate(lines) if re.match(r"\s*\[set\]\s*(#.*)?$", ln)),
                 None)
    if start is None:
        lines += ["", "[set]"]
        start = len(lines) - 1
    end = next((i for i in range(start + 1, len(lines)) if re.match(r"\s*\[", lines[i])),
               len(lines))
    for key, value in values.items():
        pat = re.compile(rf'\s*(?:"{re.escape(key)}"|{re.escape(key)})\s*=')
        at = next((i for i in range(start + 1, end) if pat.match(lines[i])), None)
        if at is not None:
            lines[at] = _set_line(key, value, lines[at])
            continue
        last = max((i for i in range(start, end) if lines[i].strip()), default=start)
        lines.insert(last + 1, _set_line(key, value))
        end += 1
    return "\n".join(lines) + "\n"


def write_scenario(path: Path, values: dict[str, float]) -> RunConfig:
    """Write ``values`` into the scenario's [set] and load it back as any run would (a file
    that no longer loads is put back as it was, and the ConfigError raised)."""
    old = path.read_text()
    write_text(path, with_set(old, values))
    try:
        return load_run(str(path))
    except ConfigError:
        write_text(path, old)
        raise


def delay_margin(k: np.ndarray, ad: np.ndarray, bd: np.ndarray, limit: int = 400) -> int:
    """The most samples of unmodelled input delay the loop stays stable with."""
    return next(d for d in range(limit) if radius_with_delay(k, ad, bd, d) >= 1.0) - 1


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--theta-max-deg", type=float, default=2.0)
    ap.add_argument("--rate-max", type=float, default=0.2, help="rad/s")
    ap.add_argument("--speed-max", type=float, default=0.5, help="m/s")
    ap.add_argument("--accel-max", type=float, default=5.0, help="rad/s^2")
    ap.add_argument("--rate", type=float, help="sample rate [Hz] (default: vehicle.toml's)")
    ap.add_argument("--write", type=Path, metavar="SCENARIO",
                    help="put the rate, gains and filter weights into this scenario's [set]")
    args = ap.parse_args(argv)
    base = load_run("paper-nodelay")
    rate = args.rate or base.vehicle.sampling.rate_hz
    k, ad, bd = design(np.radians(args.theta_max_deg), args.rate_max, args.speed_max,
                       args.accel_max, period=1.0 / rate)
    values = set_values(rate, k, base)
    for key, value in values.items():
        print(f"{key} = {value:.4g}")
    margin = delay_margin(k, ad, bd)
    print(f"stays stable with up to {margin} samples ({1e3 * margin / rate:g} ms) of "
          "unmodelled input delay (linear model, ideal sensing)")
    if args.write:
        run = write_scenario(args.write, values)
        print(f"written: {args.write} [set] ({run.vehicle.sampling.rate_hz:g} Hz)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
