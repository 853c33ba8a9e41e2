"""Monarch-butterfly morphology: masses, inertias, joint offsets and the wing planform.

Two sources, one per model variant (``decisions.md``):

* ``consistent``: everything is derived from the raw wing table of ``model.md`` section 2 with
  accurate Gauss-Legendre quadrature, the true wing centroid included;
* ``reference``: the stored values of the reference implementation, verbatim (they carry the
  halved centroid ``nu_R,y``). They ship inside the packaged reference orbits (``data/orbits/reference.json``,
  converted verbatim from the reference hover orbit, and ``reference_cg4.json``, solved from it).

Units: kg, m, kg m^2. The planform polynomials are in centimetres (highest power first), as in
the reference, and ``scale = 0.01`` converts centimetres to metres.
"""
from __future__ import annotations

import dataclasses
import json
from dataclasses import dataclass
from importlib import resources
from typing import Any, Mapping

import numpy as np

__all__ = ["Morphology", "MONARCH_WING_TABLE_CM", "monarch_morphology", "VARIANTS"]

VARIANTS = ("consistent", "reference")

#: Raw wing-shape data [cm]: rows of ``[span r, chord c, leading edge c_LE, trailing edge c_TE]``.
MONARCH_WING_TABLE_CM = np.array(
    [
        [0.0, 0.172, 0.0329, -0.1391],
        [0.4475, 0.6961, 0.2329, -0.4632],
        [0.895, 1.326, 0.3974, -0.9286],
        [1.3425, 1.9723, 0.5329, -1.4394],
        [1.79, 2.6186, 0.6595, -1.9591],
        [2.2375, 3.2319, 0.765, -2.4669],
        [2.685, 3.6628, 0.8822, -2.7806],
        [3.1325, 3.5136, 0.9702, -2.5434],
        [3.58, 3.149, 1.0346, -2.1144],
        [4.0275, 2.6849, 1.0727, -1.6122],
        [4.475, 1.8895, 1.0815, -0.808],
        [4.9225, 1.5414, 1.0845, -0.4569],
        [5.37, 1.2762, 1.0933, -0.1829],
        [5.8175, 0.746, 0.9614, 0.2154],
        [6.0997, 0.3319, 0.7621, 0.4302],
    ]
)

# Masses [kg] and body sizes [m] of model.md section 2.
_MONARCH_BODY = dict(
    m_B=1.485e-4, h_B=1.463e-2, w_B=5.680e-3,
    m_A=1.092e-4, h_A=1.738e-2, w_A=3.710e-3,
    m_R=2.510e-5, m_L=2.510e-5, rho=1.225, g=9.81, scale=0.01,
)  # fmt: skip

_VECTOR_FIELDS = ("nu_R", "nu_L", "nu_A", "mu_R", "mu_L", "mu_A")
_MATRIX_FIELDS = ("J_B", "J_R", "J_L", "J_A")
_POLY_FIELDS = ("cr_poly", "cr_LE_poly", "cr_TE_poly")


@dataclass(frozen=True, eq=False)
class Morphology:
    """Mass properties and planform of the Monarch model (SI units unless noted).

    Body frame: ``b_x`` forward, ``b_y`` towards the right wing, ``b_z`` down. Each wing's inertia
    ``J_R``/``J_L`` is about its root, in its own wing frame; ``nu_*`` are appendage centres of
    mass in the appendage frames and ``mu_*`` the joint locations in the body frame.
    """

    source: str
    rho: float
    g: float
    scale: float
    l: float  # wing span [m]
    S: float  # wing area [m^2]
    m_B: float
    h_B: float
    w_B: float
    m_A: float
    h_A: float
    w_A: float
    m_R: float
    m_L: float
    J_B: np.ndarray
    J_R: np.ndarray
    J_L: np.ndarray
    J_A: np.ndarray
    nu_R: np.ndarray
    nu_L: np.ndarray
    nu_A: np.ndarray
    mu_R: np.ndarray
    mu_L: np.ndarray
    mu_A: np.ndarray
    cr_poly: np.ndarray  # chord fit [cm -> cm], highest power first
    cr_LE_poly: np.ndarray
    cr_TE_poly: np.ndarray
    tilde_r_2: float
    tilde_r_3: float
    r_cp: float

    def __post_init__(self) -> None:
        for name in _VECTOR_FIELDS:
            arr = np.array(getattr(self, name), dtype=float)
            if arr.shape != (3,) or not np.all(np.isfinite(arr)):
                raise ValueError(f"morphology field {name} must be a finite 3-vector, got {arr!r}")
            arr.setflags(write=False)
            object.__setattr__(self, name, arr)
        for name in _MATRIX_FIELDS:
            arr = np.array(getattr(self, name), dtype=float)
            if arr.shape != (3, 3) or not np.all(np.isfinite(arr)):
                raise ValueError(f"morphology field {name} must be a finite 3x3 matrix")
            if np.max(np.abs(arr - arr.T)) > 1e-12 * np.max(np.abs(arr)):
                raise ValueError(f"morphology inertia {name} is not symmetric")
            arr.setflags(write=False)
            object.__setattr__(self, name, arr)
        for name in _POLY_FIELDS:
            arr = np.array(getattr(self, name), dtype=float)
            if arr.ndim != 1 or not np.all(np.isfinite(arr)):
                raise ValueError(f"morphology polynomial {name} must be a finite 1-d array")
            arr.setflags(write=False)
            object.__setattr__(self, name, arr)
        for name in ("m_B", "m_A", "m_R", "m_L", "l", "S", "rho", "scale"):
            if not (np.isfinite(getattr(self, name)) and getattr(self, name) > 0):
                raise ValueError(f"morphology field {name} must be positive, got {getattr(self, name)}")

    # ------------------------------------------------------------------ derived totals
    @property
    def m(self) -> float:
        """Total mass of thorax, both wings and abdomen [kg]."""
        return self.m_B + self.m_R + self.m_L + self.m_A

    def chord(self, r: np.ndarray) -> np.ndarray:
        """Chord length [m] at span stations ``r`` [m] from the fitted chord polynomial."""
        return np.polyval(self.cr_poly, np.asarray(r) / self.scale) * self.scale

    # ------------------------------------------------------------------ constructors
    @classmethod
    def derived(cls) -> "Morphology":
        """Derive the morphology from the raw wing table (the ``consistent`` variant)."""
        tab = MONARCH_WING_TABLE_CM
        r_cm = tab[:, 0]
        polys = [np.polyfit(r_cm, tab[:, k], 6) for k in (1, 2, 3)]
        cr, cle, cte = polys
        l_cm = float(r_cm.max())
        # Gauss-Legendre on [0, l]: exact for the degree-18 integrands below (c_LE^3).
        xg, wg = np.polynomial.legendre.leggauss(32)
        rg = 0.5 * l_cm * (xg + 1.0)
        wg = 0.5 * l_cm * wg
        c, le, te = (np.polyval(p, rg) for p in polys)

        def integral(values: np.ndarray) -> float:
            return float(np.dot(wg, values))

        S_cm = integral(c)
        S2, S3 = integral(c * rg**2), integral(c * rg**3)
        r2 = np.sqrt(S2 / (S_cm * l_cm**2))
        r3 = (S3 / (S_cm * l_cm**3)) ** (1.0 / 3.0)
        b = _MONARCH_BODY
        scale = b["scale"]
        areal = b["m_R"] / S_cm
        Jxx = areal * integral((le - te) * rg**2) * scale**2
        Jxy = -areal * integral((le**2 - te**2) * rg / 2.0) * scale**2
        Jyy = areal * integral((le**3 - te**3) / 3.0) * scale**2
        J_R = np.array([[Jxx, Jxy, 0.0], [Jxy, Jyy, 0.0], [0.0, 0.0, Jxx + Jyy]])
        nu_R = np.array(
            [integral((le**2 - te**2) / 2.0) / S_cm, integral((le - te) * rg) / S_cm, 0.0]
        ) * scale
        return cls(
            source="derived from the raw Monarch wing table (model.md section 2)",
            l=l_cm * scale,
            S=S_cm * scale**2,
            J_R=J_R,
            J_L=J_R * np.array([[1, -1, 1], [-1, 1, 1], [1, 1, 1]]),
            nu_R=nu_R,
            nu_L=nu_R * np.array([1.0, -1.0, 1.0]),
            cr_poly=cr,
            cr_LE_poly=cle,
            cr_TE_poly=cte,
            tilde_r_2=float(r2),
            tilde_r_3=float(r3),
            r_cp=float(l_cm * scale * r3 / r2),
            **_body_parts(),
        )

    @classmethod
    def from_dict(cls, data: Mapping[str, Any], *, source: str | None = None) -> "Morphology":
        """Build from a mapping with the reference JSON field names (extra fields are ignored)."""
        names = {f.name for f in dataclasses.fields(cls)}
        missing = sorted(names - set(data) - {"source"})
        if missing:
            raise ValueError(f"morphology is missing fields: {', '.join(missing)}")
        kwargs = {k: data[k] for k in names if k in data and k != "source"}
        kwargs = {
            k: (np.asarray(v, dtype=float) if isinstance(v, (list, tuple, np.ndarray)) else float(v))
            for k, v in kwargs.items()
        }
        return cls(source=source or str(data.get("source", "from dict")), **kwargs)

    @classmethod
    def reference(cls) -> "Morphology":
        """The reference implementation's stored morphology, verbatim (``reference`` variant)."""
        text = resources.files("fwuav_drake.data").joinpath("orbits", "reference.json").read_text()
        data = json.loads(text)
        return cls.from_dict(data["model"]["morphology"], source=data["provenance"])

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready mapping (arrays as nested lists) that :meth:`from_dict` reads back exactly."""
        out: dict[str, Any] = {}
        for f in dataclasses.fields(self):
            v = getattr(self, f.name)
            out[f.name] = v.tolist() if isinstance(v, np.ndarray) else v
        return out

    def __eq__(self, other: object) -> bool:  # arrays make the dataclass default unusable
        if not isinstance(other, Morphology):
            return NotImplemented
        return all(
            np.array_equal(getattr(self, f.name), getattr(other, f.name))
            for f in dataclasses.fields(self)
            if f.name != "source"
        )

    __hash__ = None  # type: ignore[assignment]


def _body_parts() -> dict[str, Any]:
    """Thorax and abdomen mass properties and the joint offsets (model.md section 2)."""
    b = _MONARCH_BODY
    m_B, h_B, w_B, m_A, h_A, w_A = (b[k] for k in ("m_B", "h_B", "w_B", "m_A", "h_A", "w_A"))
    J_B = np.diag([m_B * w_B**2 / 8, m_B * (w_B**2 / 16 + h_B**2 / 12), m_B * (w_B**2 / 16 + h_B**2 / 12)])
    J_A = np.diag([m_A * w_A**2 / 8, m_A * (w_A**2 / 16 + h_A**2 / 3), m_A * (w_A**2 / 16 + h_A**2 / 3)])
    return dict(
        rho=b["rho"], g=b["g"], scale=b["scale"],
        m_B=m_B, h_B=h_B, w_B=w_B, m_A=m_A, h_A=h_A, w_A=w_A, m_R=b["m_R"], m_L=b["m_L"],
        J_B=J_B, J_A=J_A,
        nu_A=np.array([-h_A / 2, 0.0, 0.0]),
        mu_R=np.array([0.0, w_B / 2, 0.0]),
        mu_L=np.array([0.0, -w_B / 2, 0.0]),
        mu_A=np.array([-h_B / 2, 0.0, 0.0]),
    )  # fmt: skip


def monarch_morphology(variant: str = "consistent") -> Morphology:
    """The morphology a model variant uses: derived (``consistent``) or stored (``reference``)."""
    if variant == "consistent":
        return Morphology.derived()
    if variant == "reference":
        return Morphology.reference()
    raise ValueError(f"unknown model variant {variant!r}; expected one of {VARIANTS}")
