r"""Synthetic Calspan/TTC-like tire test runs from a known "truth" tire.

TTC data cannot be redistributed, so tests and examples use runs generated here, written in
the real file formats (`.dat` and `.mat`, SI or USCS units, TVS_SPEC 8) and read back through
`tvsjax.tiredata.ttc` like real data.

**Truth tire.** `TruthTire` is a Pacejka Magic Formula with combined slip, in the form of
MF 5.2 (Pacejka, *Tire and Vehicle Dynamics*, 2nd ed., 2006, sec. 4.3.2: pure slip, eqs.
4.E9–4.E30; combined slip by cosine weighting functions, eqs. 4.E50–4.E67), with the MF 6.1
cornering-stiffness law $K_y = p_{Ky1}F_{z0}\sin(p_{Ky4}\arctan(F_z/(p_{Ky2}F_{z0})))$. It is NOT
the Radt/Milliken family that `tvsjax.tire` fits, so a fit cannot recover it exactly and the
fit errors measured on these data are honest. Defaults are chosen to look like an FSAE 10"
tire on the Calspan belt over 200–1100 N: μ_y 2.94 → 2.24, μ_x 3.35 → 2.75, C 13.8 → 30 kN/rad,
k_x 9.0 → 44.7 kN, small ply-steer/conicity offsets, and a camber effect (camber thrust, a
stiffness loss and a μ loss with |γ|).

Its sign convention is the project's (TVS_SPEC 0): α > 0 gives F_y > 0, S > 0 gives F_x > 0;
camber γ > 0 (top of the wheel to the right, SAE) gives camber thrust to the right.

**Runs.** Like the TTC programme: cornering runs are repeated slip-angle sweeps (triangles
0 → +max → −max → 0) at fixed load, camber and pressure; drive/brake runs are slip-ratio
sweeps at fixed slip angles. Loads step through 50, 100, 150, 200, 250 lbf (222–1112 N) with a
short ramp between them. Sampled at 100 Hz. The rig's load control is imperfect (a 1.5 %
wander of the true load) and every channel carries sensor noise. Files use SAE z-down signs:
FZ negative in compression, SA the strict SAE slip angle (SA = −α, so FY = −C·SA), SL the slip
ratio by loaded radius (the truth's slip input), SR by effective radius.
"""

from __future__ import annotations

import dataclasses
import math
import os
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from tvsjax._errors import UserError
from tvsjax._io import atomic_write, write_json
from tvsjax.tiredata.ttc import UNITS

FS = 100.0
"""Sampling rate of the synthetic runs [Hz] (Calspan TTC rate)."""

LBF = 4.4482216152605
NOMINAL_LOADS = tuple(round(x * LBF, 1) for x in (250, 200, 150, 100, 50))
"""TTC nominal normal loads 250…50 lbf in N (1112.1 … 222.4 N)."""

CHANNELS = (
    "ET", "V", "N", "SA", "IA", "RL", "RE", "P", "FX", "FY", "FZ", "MX", "MZ",
    "NFX", "NFY", "RST", "TSTI", "TSTC", "TSTO", "AMBTMP", "SR", "SL",
)  # fmt: skip
"""Channel set and order written to the files (TVS_SPEC 8)."""

_FILE_UNITS = {
    "SI": {
        "ET": "s", "V": "kph", "N": "rpm", "SA": "deg", "IA": "deg", "RL": "cm", "RE": "cm",
        "P": "kPa", "FX": "N", "FY": "N", "FZ": "N", "MX": "N-m", "MZ": "N-m", "NFX": "none",
        "NFY": "none", "RST": "degC", "TSTI": "degC", "TSTC": "degC", "TSTO": "degC",
        "AMBTMP": "degC", "SR": "none", "SL": "none",
    },
    "USCS": {
        "ET": "s", "V": "mph", "N": "rpm", "SA": "deg", "IA": "deg", "RL": "in", "RE": "in",
        "P": "psi", "FX": "lb", "FY": "lb", "FZ": "lb", "MX": "ft-lb", "MZ": "ft-lb",
        "NFX": "none", "NFY": "none", "RST": "degF", "TSTI": "degF", "TSTC": "degF",
        "TSTO": "degF", "AMBTMP": "degF", "SR": "none", "SL": "none",
    },
}  # fmt: skip

# Channel kinds for unit conversion (SI value -> file value); SA, IA are stored in rad in SI.
_KIND = {
    "ET": "time", "V": "speed", "N": "rotation", "SA": "angle", "IA": "angle", "RL": "length",
    "RE": "length", "P": "pressure", "FX": "force", "FY": "force", "FZ": "force",
    "MX": "moment", "MZ": "moment", "NFX": "ratio", "NFY": "ratio", "RST": "temperature",
    "TSTI": "temperature", "TSTC": "temperature", "TSTO": "temperature",
    "AMBTMP": "temperature", "SR": "ratio", "SL": "ratio",
}  # fmt: skip


# ---------------------------------------------------------------------------------------------
# truth tire


@dataclasses.dataclass(frozen=True)
class TruthTire:
    """MF 5.2-style Magic Formula tire with combined slip (see the module docstring).

    Parameter names follow Pacejka's (p: pure slip, r: combined slip; D peak, C shape,
    E curvature, K stiffness, H horizontal shift, V vertical shift). Units: loads N, angles
    rad; `dfz = (F_z − fz0)/fz0`.
    """

    fz0: float = 700.0
    # lateral, pure slip
    pCy1: float = 1.40
    pDy1: float = 2.55
    pDy2: float = -0.55
    pDy3: float = 3.0
    pEy1: float = -0.40
    pEy2: float = -0.20
    pKy1: float = 45.9
    pKy2: float = 0.60
    pKy3: float = 0.5
    pKy4: float = 1.0
    pHy1: float = 0.001
    pHy3: float = 0.02
    pVy1: float = 0.015
    pVy2: float = 0.0
    pVy3: float = 0.6
    pVy4: float = 0.0
    # longitudinal, pure slip
    pCx1: float = 1.60
    pDx1: float = 3.02
    pDx2: float = -0.467
    pDx3: float = 2.0
    pEx1: float = -0.30
    pEx2: float = 0.0
    pEx4: float = 0.10
    pKx1: float = 42.5
    pKx2: float = 0.0
    pKx3: float = -0.08
    pHx1: float = 0.0005
    pVx1: float = 0.0
    # combined slip (cosine weighting functions)
    rBx1: float = 12.0
    rBx2: float = 10.0
    rCx1: float = 1.0
    rEx1: float = 0.0
    rHx1: float = 0.0
    rBy1: float = 10.0
    rBy2: float = 8.0
    rBy3: float = 0.0
    rCy1: float = 1.0
    rEy1: float = 0.0
    rHy1: float = 0.0
    rVy1: float = 0.02
    rVy4: float = 5.0
    rVy5: float = 1.9
    rVy6: float = 10.0

    def to_dict(self) -> dict[str, float]:
        return dataclasses.asdict(self)

    # load-dependent characteristics ------------------------------------------------------
    def _dfz(self, fz):
        return (np.asarray(fz, dtype=float) - self.fz0) / self.fz0

    def mu_y(self, fz, camber=0.0):
        """Peak lateral friction coefficient D_y/F_z [-]."""
        g = np.asarray(camber, dtype=float)
        return (self.pDy1 + self.pDy2 * self._dfz(fz)) * (1.0 - self.pDy3 * g**2)

    def mu_x(self, fz, camber=0.0):
        """Peak longitudinal friction coefficient D_x/F_z [-]."""
        g = np.asarray(camber, dtype=float)
        return (self.pDx1 + self.pDx2 * self._dfz(fz)) * (1.0 - self.pDx3 * g**2)

    def cornering_stiffness(self, fz, camber=0.0):
        """K_y = dF_y/dα of the pure-slip curve at α_y = 0 [N/rad] (MF 6.1 form)."""
        fz = np.asarray(fz, dtype=float)
        g = np.abs(np.asarray(camber, dtype=float))
        return (
            self.pKy1
            * self.fz0
            * np.sin(self.pKy4 * np.arctan(fz / (self.pKy2 * self.fz0)))
            * (1.0 - self.pKy3 * g)
        )

    def kx(self, fz):
        """K_x = dF_x/dκ of the pure-slip curve at κ_x = 0 [N per unit slip]."""
        fz = np.asarray(fz, dtype=float)
        dfz = self._dfz(fz)
        return fz * (self.pKx1 + self.pKx2 * dfz) * np.exp(self.pKx3 * dfz)

    # forces --------------------------------------------------------------------------------
    def pure_fy(self, fz, alpha, camber=0.0):
        fz = np.asarray(fz, dtype=float)
        g = np.asarray(camber, dtype=float)
        dfz = self._dfz(fz)
        ay = np.asarray(alpha, dtype=float) + self.pHy1 + self.pHy3 * g
        d = self.mu_y(fz, g) * fz
        e = np.minimum(self.pEy1 + self.pEy2 * dfz, 1.0)
        ky = self.cornering_stiffness(fz, g)
        b = ky / (self.pCy1 * d)
        bx = b * ay
        svy = fz * (self.pVy1 + self.pVy2 * dfz + (self.pVy3 + self.pVy4 * dfz) * g)
        return d * np.sin(self.pCy1 * np.arctan(bx - e * (bx - np.arctan(bx)))) + svy

    def pure_fx(self, fz, slip, camber=0.0):
        fz = np.asarray(fz, dtype=float)
        dfz = self._dfz(fz)
        kx_ = np.asarray(slip, dtype=float) + self.pHx1
        d = self.mu_x(fz, camber) * fz
        e = np.minimum((self.pEx1 + self.pEx2 * dfz) * (1.0 - self.pEx4 * np.sign(kx_)), 1.0)
        b = self.kx(fz) / (self.pCx1 * d)
        bx = b * kx_
        return d * np.sin(self.pCx1 * np.arctan(bx - e * (bx - np.arctan(bx)))) + fz * self.pVx1

    def forces(self, fz, alpha, slip, camber=0.0):
        """Combined-slip forces (F_x, F_y) [N] at load `fz` [N] (> 0), slip angle `alpha`
        [rad] (project sign: α > 0 → F_y > 0), SAE slip ratio `slip`, camber [rad]."""
        fz = np.asarray(fz, dtype=float)
        alpha = np.asarray(alpha, dtype=float)
        slip = np.asarray(slip, dtype=float)
        g = np.asarray(camber, dtype=float)
        dfz = self._dfz(fz)
        # G_xα (Pacejka 4.E54–4.E57)
        bxa = self.rBx1 * np.cos(np.arctan(self.rBx2 * slip))
        a_s = alpha + self.rHx1

        def _w(c, b, e, x):
            bx = b * x
            return np.cos(c * np.arctan(bx - e * (bx - np.arctan(bx))))

        gxa = _w(self.rCx1, bxa, self.rEx1, a_s) / _w(self.rCx1, bxa, self.rEx1, self.rHx1)
        fx = gxa * self.pure_fx(fz, slip, g)
        # G_yκ and S_Vyκ (Pacejka 4.E58–4.E67)
        byk = self.rBy1 * np.cos(np.arctan(self.rBy2 * (alpha - self.rBy3)))
        k_s = slip + self.rHy1
        gyk = _w(self.rCy1, byk, self.rEy1, k_s) / _w(self.rCy1, byk, self.rEy1, self.rHy1)
        dvyk = self.mu_y(fz, g) * fz * self.rVy1 * np.cos(np.arctan(self.rVy4 * alpha))
        svyk = dvyk * np.sin(self.rVy5 * np.arctan(self.rVy6 * slip))
        del dfz
        fy = gyk * self.pure_fy(fz, alpha, g) + svyk
        return fx, fy


# ---------------------------------------------------------------------------------------------
# time histories


def _ramp(a: float, b: float, n: int) -> np.ndarray:
    return np.linspace(a, b, n, endpoint=False)


def _triangle(amp: float, rate: float, n_sweeps: int) -> np.ndarray:
    """0 → +amp → −amp → 0, `n_sweeps` times, at `rate` per second (100 Hz samples)."""
    n_q = max(2, int(round(amp / rate * FS)))
    one = np.concatenate([_ramp(0, amp, n_q), _ramp(amp, -amp, 2 * n_q), _ramp(-amp, 0, n_q)])
    return np.tile(one, n_sweeps)


def _segment_schedule(segments, transition_s: float):
    """Concatenate (load, camber, alpha, slip) segments with load/camber ramps between them."""
    fz, gam, al, sl, seg = [], [], [], [], []
    prev_fz, prev_g = 0.0, None
    n_tr = max(1, int(round(transition_s * FS)))
    for i, (load, camber, alpha, slip) in enumerate(segments):
        g0 = camber if prev_g is None else prev_g
        start_fz = prev_fz if prev_fz > 0 else 0.2 * load
        fz.append(_ramp(start_fz, load, n_tr))
        gam.append(_ramp(g0, camber, n_tr))
        al.append(np.full(n_tr, alpha[0] if alpha.size else 0.0))
        sl.append(np.full(n_tr, slip[0] if slip.size else 0.0))
        seg.append(np.full(n_tr, -1))
        n = alpha.size
        fz.append(np.full(n, load))
        gam.append(np.full(n, camber))
        al.append(alpha)
        sl.append(slip)
        seg.append(np.full(n, i))
        prev_fz, prev_g = load, camber
    return (np.concatenate(v) for v in (fz, gam, al, sl, seg))


def simulate_run(
    truth: TruthTire,
    segments: Sequence[tuple[float, float, np.ndarray, np.ndarray]],
    rng: np.random.Generator,
    *,
    speed_kph: float = 40.0,
    pressure_kpa: float = 82.7,
    transition_s: float = 1.0,
    noise: float = 1.0,
) -> dict[str, np.ndarray]:
    """Channels (SI: s, m/s, rad/s, rad, m, Pa, N, N·m, °C) of one run, SAE z-down signs.

    `segments`: (nominal load [N], camber [rad], α(t) [rad, project sign], slip(t)) per test
    point; a ramp of `transition_s` at the first α and slip of each segment moves the load
    and camber. `noise` scales every sensor noise (0: noise-free channels, the true inputs).
    """
    fz_nom, gam, alpha, slip, _ = _segment_schedule(segments, transition_s)
    n = fz_nom.size
    t = np.arange(n) / FS
    # rig load control: slow wander of the true load around the set point
    phase = rng.uniform(0, 2 * np.pi)
    fz = fz_nom * (1.0 + 0.015 * np.sin(2 * np.pi * 0.7 * t + phase))
    fz = np.maximum(fz, 1.0)
    fx, fy = truth.forces(fz, alpha, slip, gam)

    def nz(sigma, size=n):
        return noise * sigma * rng.standard_normal(size)

    v = speed_kph / 3.6 * (1.0 + nz(0.002))
    rl = 0.2032 - fz / 120_000.0  # loaded radius: 8 in free, 120 kN/m vertical stiffness
    re = 0.2010 - fz / 1_000_000.0
    omega = v * (1.0 + slip) / rl  # SL = ω·RL/V − 1 is the truth's slip input
    sr = omega * re / v - 1.0
    trail = 0.02 * np.clip(1.0 - np.abs(alpha) / 0.2, 0.0, 1.0)
    mz = trail * fy  # SAE: −(project α) = SA, so −t·FY per strict SAE α becomes +t·F_y here
    mx = -0.01 * fy
    temp_c = 35.0 + 15.0 * (1.0 - np.exp(-t / 90.0)) + 10.0 * np.abs(alpha) / 0.2
    fz_meas = fz + nz(4.0)
    fx_meas = fx + nz(6.0) + nz(0.005) * np.abs(fx)
    fy_meas = fy + nz(6.0) + nz(0.005) * np.abs(fy)
    ch = {
        "ET": t,
        "V": v,
        "N": omega,
        "SA": -(alpha + nz(0.03 * math.pi / 180)),  # strict SAE slip angle
        "IA": gam + nz(0.02 * math.pi / 180),
        "RL": rl + nz(2e-4),
        "RE": re + nz(2e-4),
        "P": pressure_kpa * 1e3 * (1.0 + nz(0.003)),
        "FX": fx_meas,
        "FY": fy_meas,
        "FZ": -fz_meas,  # SAE z-down: compression negative
        "MX": mx + nz(0.3),
        "MZ": mz + nz(0.3),
        "NFX": fx_meas / np.maximum(fz_meas, 1.0),
        "NFY": fy_meas / np.maximum(fz_meas, 1.0),
        "RST": 30.0 + nz(0.2),
        "TSTI": temp_c + 2.0 + nz(0.3),
        "TSTC": temp_c + nz(0.3),
        "TSTO": temp_c - 2.0 + nz(0.3),
        "AMBTMP": 24.0 + nz(0.1),
        "SR": sr + nz(0.002),
        "SL": slip + nz(0.001),
    }
    return ch


# run programmes --------------------------------------------------------------------------------

SIZES = {
    # name: (loads, cornering cambers [deg], SA amplitude [deg], SA rate [deg/s], sweeps,
    #        drive/brake slip angles [deg, SAE], SL amplitude, SL rate [1/s], transition [s])
    "full": (NOMINAL_LOADS, (0.0, 2.0, 4.0), 12.0, 6.0, 2, (0.0, -3.0, -6.0), 0.18, 0.1, 1.0),
    "small": (NOMINAL_LOADS, (0.0, 4.0), 12.0, 12.0, 1, (0.0, -4.0), 0.18, 0.2, 0.5),
}


def cornering_segments(loads, cambers_deg, amp_deg, rate_deg_s, n_sweeps):
    """Slip-angle sweeps at each camber and load, at zero slip ratio."""
    sweep = np.deg2rad(_triangle(amp_deg, rate_deg_s, n_sweeps))
    return [
        (load, math.radians(g), sweep, np.zeros_like(sweep)) for g in cambers_deg for load in loads
    ]


def drive_brake_segments(loads, sa_deg, amp, rate, camber_deg=0.0):
    """Slip-ratio sweeps at each fixed (SAE) slip angle and load."""
    sweep = _triangle(amp, rate, 1)
    out = []
    for sa in sa_deg:
        for load in loads:
            out.append((load, math.radians(camber_deg), np.full(sweep.size, -math.radians(sa)),
                        sweep))  # fmt: skip
    return out


# ---------------------------------------------------------------------------------------------
# writers


def _to_file_units(channels: dict[str, np.ndarray], units: str) -> tuple[list, list, np.ndarray]:
    if units not in _FILE_UNITS:
        raise UserError(f"units must be 'SI' or 'USCS', got {units!r}")
    table = _FILE_UNITS[units]
    names, unit_list, cols = [], [], []
    for name in CHANNELS:
        if name not in channels:
            continue
        u = table[name]
        scale, offset = UNITS[_KIND[name]][u.lower()]
        cols.append((np.asarray(channels[name], dtype=float) - offset) / scale)
        names.append(name)
        unit_list.append(u)
    return names, unit_list, np.stack(cols, axis=1)


def write_dat(
    path: str | os.PathLike, channels: dict[str, np.ndarray], *, units: str = "SI", title: str = ""
) -> Path:
    """Write SI `channels` as a TTC `.dat` file: title, names, units lines, tab separated."""
    names, unit_list, data = _to_file_units(channels, units)
    path = Path(path)
    with atomic_write(path, "w", encoding="utf-8", newline="\n") as fh:
        fh.write((title or path.stem) + "\n")
        fh.write("\t".join(names) + "\n")
        fh.write("\t".join(unit_list) + "\n")
        np.savetxt(fh, data, fmt="%.6g", delimiter="\t")
    return path


def write_mat(
    path: str | os.PathLike,
    channels: dict[str, np.ndarray],
    *,
    units: str = "SI",
    tireid: str = "",
    testid: str = "",
) -> Path:
    """Write SI `channels` as a TTC-style `.mat` file (one column vector per channel, a
    `channel` struct with `name` and `units` cell arrays, `tireid`, `testid`)."""
    import scipy.io

    names, unit_list, data = _to_file_units(channels, units)
    mdict: dict[str, object] = {n: data[:, i : i + 1] for i, n in enumerate(names)}
    mdict["channel"] = {
        "name": np.array(names, dtype=object),
        "units": np.array(unit_list, dtype=object),
    }
    mdict["tireid"] = tireid
    mdict["testid"] = testid
    path = Path(path)
    with atomic_write(path, "wb") as fh:
        scipy.io.savemat(fh, mdict, format="5", do_compression=True, oned_as="column")
    return path


# ---------------------------------------------------------------------------------------------
# the whole programme


TIREID = "SYN10"
"""Tire id written into the synthetic files."""


def generate_runs(
    *, seed: int = 0, size: str = "full", truth: TruthTire | None = None, noise: float = 1.0
) -> dict[str, dict[str, np.ndarray]]:
    """The synthetic test programme as SI channel dicts: {"cornering": ..., "drivebrake": ...}.

    Deterministic for a given `seed`; each run draws from its own spawned random stream.
    """
    if size not in SIZES:
        raise UserError(f"size must be one of {sorted(SIZES)}, got {size!r}")
    truth = truth or TruthTire()
    loads, cambers, sa_amp, sa_rate, n_sw, db_sa, sl_amp, sl_rate, tr = SIZES[size]
    rngs = [np.random.default_rng(s) for s in np.random.SeedSequence(seed).spawn(2)]
    corner = simulate_run(
        truth,
        cornering_segments(loads, cambers, sa_amp, sa_rate, n_sw),
        rngs[0],
        transition_s=tr,
        noise=noise,
    )
    db = simulate_run(
        truth,
        drive_brake_segments(loads, db_sa, sl_amp, sl_rate),
        rngs[1],
        transition_s=tr,
        noise=noise,
    )
    return {"cornering": corner, "drivebrake": db}


def generate(
    out_dir: str | os.PathLike,
    *,
    seed: int = 0,
    size: str = "full",
    formats: Sequence[str] = ("dat",),
    units: Sequence[str] = ("SI",),
    truth: TruthTire | None = None,
    noise: float = 1.0,
) -> list[Path]:
    """Write the synthetic programme into `out_dir`: one file per run, format and unit system
    (`synth_cornering_SI.dat`, `synth_drivebrake_USCS.mat`, ...), plus `truth.json` (the truth
    tire's parameters and the generator settings). Returns the data file paths."""
    for f in formats:
        if f not in ("dat", "mat"):
            raise UserError(f"format must be 'dat' or 'mat', got {f!r}")
    for u in units:
        if u not in _FILE_UNITS:
            raise UserError(f"units must be 'SI' or 'USCS', got {u!r}")
    truth = truth or TruthTire()
    runs = generate_runs(seed=seed, size=size, truth=truth, noise=noise)
    out = Path(out_dir)
    paths = []
    for i, (name, ch) in enumerate(runs.items(), start=1):
        for u in units:
            for f in formats:
                p = out / f"synth_{name}_{u}.{f}"
                title = f"{TIREID} run{i} synthetic {name} ({u}), seed {seed}, truth MF5.2"
                if f == "dat":
                    write_dat(p, ch, units=u, title=title)
                else:
                    write_mat(p, ch, units=u, tireid=TIREID, testid=f"run{i} {name}")
                paths.append(p)
    write_json(
        out / "truth.json",
        {
            "model": "Magic Formula 5.2-style combined slip (tvsjax.tiredata.synthetic.TruthTire)",
            "seed": seed,
            "size": size,
            "noise": noise,
            "params": truth.to_dict(),
            "files": [p.name for p in paths],
        },
    )
    return paths
