"""The parametric face of the synthetic world: identities, expression controls, surfaces.

Every surface point of the face is addressed by a parameter pair ``(u, t)``:

* ``u`` in [0, 1) runs once around the mouth (angle ``theta = 2 pi u``): the
  subject's left mouth corner (+x) at ``u = 0``, the upper lip for
  ``u in (0, 0.5)``, the right corner (-x) at ``u = 0.5``, the lower lip for
  ``u in (0.5, 1)``.
* ``t`` in [0, 1] runs outward: ``t in [0, T_MOUTH]`` is the mouth region (lip
  cross-section parameter ``s = t / T_MOUTH``: mucosa deep inside the mouth at
  ``s = 0``, the inner lip edge at ``S_INNER``, the vermilion, the vermilion
  border (outer lip contour) at ``S_BORDER``, then skin out to the mouth-region
  boundary at ``s = 1``); ``t in [T_MOUTH, 1]`` is the rest of the face out to
  the face outline.

A lip's shape is a 2D **cross-section profile** ``(rho, z)(s)`` (``rho``
"radially outward" from the lip line in the frontal plane, ``z`` toward the
camera) swept along the mouth curve. Rolling a lip in or out *rotates* the lip
part of the profile about a hinge at the vermilion border; pucker shortens the
mouth curve and pushes the lips forward; compression flattens the profile and
bulges the skin; sticky lips glue the upper and lower contact zones over a
central interval that shrinks as the jaw opens. These are the nonlinear
phenomena a linear blendshape tracker cannot represent.

Any tessellation of the ``(u, t)`` domain (the dense HQ "studio" topology, the
coarse tracker topology) is evaluated by the same function :func:`evaluate`,
which is vectorized over frames and vertices. Units are cm; the face space has
the mouth centre at the origin, +Y up and the face looking toward +Z.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field, fields

import numpy as np
from scipy.interpolate import CubicSpline

from liplab.errors import InputError

# --- parameter domain -------------------------------------------------------
T_MOUTH = 0.45          # t at the mouth-region boundary
S_INNER = 0.27          # s of the inner lip edge (contact point of closed lips)
S_BORDER = 0.55         # s of the vermilion border (outer lip contour)
S_MUCOSA_VISIBLE = 0.17  # mucosa deeper than this is labelled mouth interior

# Lip cross-section knots: rho_k = RHO_H[k] * h + RHO_C[k], z_k = Z_F[k] * f + Z_C[k]
# (h: vermilion height, f: fullness, both cm). Decided by eye on side views.
_S_KNOTS = np.array([0.00, 0.10, 0.20, S_INNER, 0.36, 0.46, S_BORDER, 0.68, 0.82, 1.00])
_RHO_H = np.array([0.35, 0.12, 0.02, 0.00, 0.15, 0.55, 1.00, 1.00, 1.00, 1.00])
_RHO_C = np.array([0.15, 0.08, 0.00, 0.00, 0.00, 0.00, 0.00, 0.35, 0.85, 1.60])
_Z_F = np.array([0.00, 0.00, 0.00, 0.00, 0.62, 0.95, 0.30, 0.15, 0.00, 0.00])
_Z_C = np.array([-1.05, -0.62, -0.22, 0.00, 0.00, 0.00, 0.00, 0.00, 0.05, 0.00])
_RHO_MOUTH_END = 1.60   # rho beyond the border at s = 1 (plus h)

JAW_PIVOT = np.array([0.0, 1.5, -8.5])     # temporomandibular axis (cm, face space)
HEAD_CENTRE = np.array([0.0, 3.0, -8.0])   # centre of head rotations
EYE_CENTRES = np.array([[-3.2, 7.2], [3.2, 7.2]])  # planar (x, y), subject's right first


# --- identities -------------------------------------------------------------
@dataclass(frozen=True)
class Identity:
    """Shape and colour of one subject (all lengths in cm, colours linear RGB)."""

    name: str = "generic"
    upper_height: float = 0.85     # vermilion height of the upper lip at the centre
    lower_height: float = 1.05     # vermilion height of the lower lip at the centre
    upper_fullness: float = 0.40   # forward bulge of the upper vermilion
    lower_fullness: float = 0.45   # forward bulge of the lower vermilion
    mouth_half_width: float = 2.50
    cupid_bow: float = 0.15        # height of the cupid's bow peaks relative to the centre dip
    philtrum: float = 0.12         # depth of the philtrum groove
    chin: float = 1.00             # chin prominence (scale)
    face_width: float = 1.00       # horizontal scale of the head
    nose: float = 1.00             # nose size (scale)
    skin_rgb: tuple = (0.62, 0.42, 0.33)
    lip_rgb: tuple = (0.62, 0.28, 0.27)
    lip_contrast: float = 1.0      # 1 = lip_rgb as given; <1 moves the lips toward the skin colour
    # person-specific expression style: how this subject's lips move (the tracker's generic
    # blendshapes cannot follow these, because they change the *shape* of a motion, not its size)
    roll_hinge: float = 0.0        # shift of the rolling hinge along the profile (s units; + = onto the skin)
    roll_gain: float = 1.0         # scale of the maximal roll angles
    pucker_style: float = 1.0      # >1: protrudes more and narrows less; <1: narrows more
    lip_softness: float = 1.0      # flattening and bulging under compression, reach of sticky contact
    asymmetry: float = 0.0         # left/right imbalance of corner motion and rolling (+ = left side stronger)
    roll_curl: float = 0.0         # 0: the lip rolls as a rigid flap about its hinge; 1: it curls toward its edge
    roll_focus: float = 0.0        # 0: rolls evenly along the mouth; >1: rolling concentrated at the centre

    @classmethod
    def from_dict(cls, d: dict) -> "Identity":
        known = {f.name for f in fields(cls)}
        unknown = sorted(set(d) - known)
        if unknown:
            raise InputError(f"unknown identity keys {unknown}; valid keys: {sorted(known)}")
        d = dict(d)
        for k in ("skin_rgb", "lip_rgb"):
            if k in d:
                d[k] = tuple(float(x) for x in d[k])
        ident = cls(**d)
        ident.check()
        return ident

    def check(self) -> None:
        bounds = {"upper_height": (0.3, 1.6), "lower_height": (0.3, 1.8), "upper_fullness": (0.1, 0.9),
                  "lower_fullness": (0.1, 0.9), "mouth_half_width": (1.8, 3.4), "cupid_bow": (0.0, 0.35),
                  "philtrum": (0.0, 0.3), "chin": (0.5, 1.6), "face_width": (0.8, 1.25), "nose": (0.7, 1.4),
                  "lip_contrast": (0.0, 1.5), "roll_hinge": (-0.08, 0.15), "roll_gain": (0.6, 1.4),
                  "pucker_style": (0.6, 1.4), "lip_softness": (0.5, 1.6), "asymmetry": (-0.35, 0.35),
                  "roll_curl": (0.0, 1.0), "roll_focus": (0.0, 2.0)}
        for k, (lo, hi) in bounds.items():
            v = getattr(self, k)
            if not (lo <= v <= hi):
                raise InputError(f"identity {self.name}: {k} = {v} is outside [{lo}, {hi}]")

    def as_vector(self) -> np.ndarray:
        """Shape parameters (no colours) as a vector, in :data:`SHAPE_PARAMS` order."""
        return np.array([getattr(self, k) for k in SHAPE_PARAMS], dtype=np.float64)

    def to_dict(self) -> dict:
        return asdict(self)


SHAPE_PARAMS = ("upper_height", "lower_height", "upper_fullness", "lower_fullness", "mouth_half_width",
                "cupid_bow", "philtrum", "chin", "face_width", "nose")
STYLE_PARAMS = ("roll_hinge", "roll_gain", "pucker_style", "lip_softness", "asymmetry", "roll_curl", "roll_focus")

GENERIC = Identity()


# --- expression controls ----------------------------------------------------
CONTROLS = (
    "jaw_open",
    "smile_L", "smile_R", "frown_L", "frown_R", "smirk_L", "smirk_R", "stretch_L", "stretch_R",
    "pucker", "funnel", "protrude_upper", "protrude_lower",
    "roll_in_upper", "roll_in_lower", "roll_out_upper", "roll_out_lower",
    "press", "puff", "mouth_left", "mouth_right",
    "upper_raise_L", "upper_raise_R", "lower_depress_L", "lower_depress_R",
    "sticky",
)
CONTROL_INDEX = {name: i for i, name in enumerate(CONTROLS)}
N_CONTROLS = len(CONTROLS)

ROLL_IN_MAX = np.deg2rad(100.0)    # rotation of the lip cross-section at roll_in = 1
ROLL_OUT_MAX = np.deg2rad(70.0)
JAW_MAX = np.deg2rad(21.0)


def controls(**values: float) -> np.ndarray:
    """Control vector (N_CONTROLS,) from keyword values; unknown names or values outside [0, 1] raise."""
    c = np.zeros(N_CONTROLS)
    for k, v in values.items():
        if k not in CONTROL_INDEX:
            raise InputError(f"unknown expression control '{k}'; valid: {', '.join(CONTROLS)}")
        if not (0.0 <= float(v) <= 1.0):
            raise InputError(f"expression control {k} = {v} is outside [0, 1]")
        c[CONTROL_INDEX[k]] = float(v)
    return c


def check_controls(c: np.ndarray) -> np.ndarray:
    c = np.atleast_2d(np.asarray(c, dtype=np.float64))
    if c.shape[-1] != N_CONTROLS:
        raise InputError(f"expected {N_CONTROLS} expression controls per frame, got {c.shape[-1]}")
    if not np.all(np.isfinite(c)):
        raise InputError("expression controls contain NaN or Inf")
    if c.min() < -1e-9 or c.max() > 1 + 1e-9:
        bad = np.argwhere((c < -1e-9) | (c > 1 + 1e-9))[0]
        raise InputError(f"expression control {CONTROLS[bad[1]]} = {c[tuple(bad)]:.3f} at frame {bad[0]} "
                         f"is outside [0, 1]")
    return np.clip(c, 0.0, 1.0)


# --- topologies ---------------------------------------------------------------
@dataclass
class Topology:
    """A tessellation of the (u, t) domain.

    Attributes:
        u, t: (N,) parameters of each vertex.
        faces: (T, 3) int32 triangles, counter-clockwise seen from the front.
        corner_uv: (T, 3, 2) texture coordinates per face corner (u unwrapped across the seam).
        name: "hq" or "tracker" (or a user's name).
    """

    u: np.ndarray
    t: np.ndarray
    faces: np.ndarray
    corner_uv: np.ndarray
    name: str = "hq"
    _aux: dict = field(default_factory=dict, repr=False)

    @property
    def n_vertices(self) -> int:
        return int(self.u.shape[0])

    @property
    def s(self) -> np.ndarray:
        """Lip cross-section parameter (valid inside the mouth region, > 1 outside)."""
        return self.t / T_MOUTH

    def mouth_vertices(self) -> np.ndarray:
        """(N,) bool: vertices of the mouth region (the correction / metric region)."""
        return self.t <= T_MOUTH + 1e-9

    def lip_vertices(self, margin: float = 0.1) -> np.ndarray:
        """(N,) bool: lip vertices (vermilion, visible mucosa) plus ``margin`` of s beyond the border."""
        return (self.s >= S_INNER - 0.1) & (self.s <= S_BORDER + margin)

    def face_labels(self) -> np.ndarray:
        """(T,) uint8 render labels (see :data:`liplab.render.labels.LABELS`) from face-centre parameters."""
        from liplab.render.labels import LABELS

        uc, sc = self._face_centre_params()
        upper = np.sin(2 * np.pi * uc) > 0
        labels = np.full(self.faces.shape[0], LABELS["skin"], np.uint8)
        lip = sc < S_BORDER
        labels[lip & upper] = LABELS["upper_lip"]
        labels[lip & ~upper] = LABELS["lower_lip"]
        labels[sc < S_MUCOSA_VISIBLE] = LABELS["mouth_interior"]
        return labels

    def _face_centre_params(self):
        u3 = self.u[self.faces]
        # unwrap u across the seam before averaging
        u3 = np.where(u3 - u3[:, :1] > 0.5, u3 - 1.0, np.where(u3 - u3[:, :1] < -0.5, u3 + 1.0, u3))
        return np.mod(u3.mean(1), 1.0), self.s[self.faces].mean(1)


def _t_of_s(s: np.ndarray) -> np.ndarray:
    return s * T_MOUTH


def grid_topology(n_u: int, s_values: np.ndarray, t_outer: np.ndarray, *, stagger: bool = False,
                  name: str = "hq") -> Topology:
    """Structured (u, t) grid: ``n_u`` samples around the mouth times rings.

    Args:
        n_u: samples around the mouth (periodic).
        s_values: increasing lip-profile parameters of the mouth-region rings (end at 1).
        t_outer: increasing t values of the outer-face rings (> T_MOUTH, end at 1).
        stagger: offset every other ring by half a cell (a different triangulation, used by the tracker).
    """
    rings_t = np.concatenate([_t_of_s(np.asarray(s_values, float)), np.asarray(t_outer, float)])
    n_r = rings_t.size
    j = np.arange(n_r)
    i = np.arange(n_u)
    offset = (j % 2) * 0.5 if stagger else np.zeros(n_r)
    U = (i[None, :] + offset[:, None]) / n_u
    u = np.mod(U, 1.0).ravel()
    t = np.repeat(rings_t, n_u)
    idx = (j[:, None] * n_u + i[None, :])
    nxt = np.roll(idx, -1, axis=1)
    a, b = idx[:-1], nxt[:-1]       # ring j
    c, d = idx[1:], nxt[1:]         # ring j + 1
    if stagger:
        # ring j+1 is shifted by +half a cell on odd j (and ring j on even j the other way);
        # triangulate each quad with the diagonal that follows the shift
        odd = (j[:-1] % 2 == 1)[:, None]
        t1 = np.where(odd[..., None], np.stack([a, b, d], -1), np.stack([a, b, c], -1))
        t2 = np.where(odd[..., None], np.stack([a, d, c], -1), np.stack([b, d, c], -1))
    else:
        t1 = np.stack([a, b, d], -1)
        t2 = np.stack([a, d, c], -1)
    faces = np.concatenate([t1.reshape(-1, 3), t2.reshape(-1, 3)]).astype(np.int32)
    # Orientation: u increases counter-clockwise seen from the front (x = cos, y = sin) and t
    # outward, so (a, b, d) winds clockwise seen from the front: flip so front normals point +z.
    faces = faces[:, [0, 2, 1]].copy()
    uv_u = U.ravel()[faces]
    uv_u = np.where(uv_u - uv_u[:, :1] > 0.5, uv_u - 1.0, np.where(uv_u - uv_u[:, :1] < -0.5, uv_u + 1.0, uv_u))
    corner_uv = np.stack([uv_u, t[faces]], axis=-1).astype(np.float32)
    return Topology(u=u, t=t, faces=faces, corner_uv=corner_uv, name=name)


def hq_topology(resolution: str = "default") -> Topology:
    """The dense "studio" topology. ``default``: 360 x 40 mouth-region vertices (14,400)."""
    n_u, n_s, n_out = {"quick": (240, 28, 20), "default": (360, 40, 34), "paper": (360, 40, 34)}[resolution]
    # denser sampling across the vermilion and the inner lip edge
    x = np.linspace(0.0, 1.0, n_s)
    s_values = x + 0.12 * np.sin(2 * np.pi * x) / (2 * np.pi) * -1
    s_values = np.sort(np.clip(s_values, 0, 1))
    t_outer = T_MOUTH + (1 - T_MOUTH) * (np.linspace(0, 1, n_out + 1)[1:] ** 1.35)
    return grid_topology(n_u, s_values, t_outer, name="hq")


def tracker_topology() -> Topology:
    """The coarse tracker topology: another tessellation (staggered), no mucosa (lips end at the inner edge)."""
    n_u, n_s, n_out = 112, 12, 16
    s_values = S_INNER + (1 - S_INNER) * np.linspace(0, 1, n_s) ** 1.15
    t_outer = T_MOUTH + (1 - T_MOUTH) * (np.linspace(0, 1, n_out + 1)[1:] ** 1.25)
    return grid_topology(n_u, s_values, t_outer, stagger=True, name="tracker")


# --- the face surface -------------------------------------------------------
def _smoothstep(e0, e1, x):
    y = np.clip((x - e0) / (e1 - e0), 0.0, 1.0)
    return y * y * (3 - 2 * y)


_SPLINE_CACHE: dict = {}


def _profile_basis(s: np.ndarray) -> np.ndarray:
    """(N, K) natural-cubic-spline basis of the lip profile knots at parameters s (clipped to [0, 1])."""
    key = (s.shape, hash(s.tobytes()))
    if key not in _SPLINE_CACHE:
        spline = CubicSpline(_S_KNOTS, np.eye(_S_KNOTS.size), bc_type="natural")
        _SPLINE_CACHE.clear() if len(_SPLINE_CACHE) > 16 else None
        _SPLINE_CACHE[key] = spline(np.clip(s, 0.0, 1.0))
    return _SPLINE_CACHE[key]


def _c(ctrl: np.ndarray, name: str) -> np.ndarray:
    """(B, 1) column of one control, broadcasting against (B, N) vertex arrays."""
    return ctrl[:, CONTROL_INDEX[name]][:, None]


def _face_height(x, y, ident: Identity):
    """Frontal height field z(x, y) of the neutral face (cm, face space), without the lips."""
    fw = ident.face_width
    ax, by, cz = 7.4 * fw, 12.0, 10.5
    q = 1.0 - (x / ax) ** 2 - ((y - 5.0) / by) ** 2
    # continue smoothly past the ellipsoid silhouette so the outline region never produces NaNs
    z = -9.0 + cz * np.sqrt(np.maximum(q, 0.02)) - 4.0 * np.maximum(0.02 - q, 0.0)
    z = z + 0.85 * np.exp(-(x ** 2 / (2 * 2.6 ** 2) + (y + 0.4) ** 2 / (2 * 2.2 ** 2)))          # muzzle
    n = ident.nose
    z = z + 2.1 * n * np.exp(-(x ** 2 / (2 * (0.75 * n) ** 2) + (y - 3.7) ** 2 / (2 * 1.35 ** 2)))  # nose
    z = z + 0.9 * n * np.exp(-(x ** 2 / (2 * 0.55 ** 2)) - (y - 6.0) ** 2 / (2 * 1.6 ** 2))        # bridge
    for ex, ey in EYE_CENTRES:
        z = z - 1.0 * np.exp(-((x - ex * fw) ** 2 + (y - ey) ** 2) / (2 * 1.15 ** 2))               # sockets
        z = z + 0.35 * np.exp(-((x - 1.35 * ex * fw) ** 2 / (2 * 1.3 ** 2) + (y - 5.0) ** 2 / 2.0))   # cheekbones
    z = z + 0.35 * np.exp(-(y - 8.8) ** 2 / (2 * 0.6 ** 2)) * np.exp(-x ** 2 / 30.0)                # brow ridge
    z = z + 0.55 * ident.chin * np.exp(-(x ** 2 / (2 * 1.7 ** 2) + (y + 4.3) ** 2 / (2 * 1.1 ** 2)))  # chin
    z = z - 0.28 * np.exp(-(x ** 2 / (2 * 1.9 ** 2) + (y + 2.5) ** 2 / (2 * 0.45 ** 2)))              # sulcus
    philtrum_window = _smoothstep(0.9, 1.3, y) * (1 - _smoothstep(2.3, 2.8, y))
    groove = np.exp(-x ** 2 / (2 * 0.22 ** 2)) - 0.5 * np.exp(-(np.abs(x) - 0.45) ** 2 / (2 * 0.12 ** 2))
    z = z - ident.philtrum * philtrum_window * groove
    return z


def _face_outline_rho(cx, cy, dx, dy, ident: Identity):
    """Distance along the ray (cx, cy) + rho (dx, dy) to the face outline ellipse (centre (0, 4))."""
    a, b = 7.0 * ident.face_width, 11.0
    px, py = cx / a, (cy - 4.0) / b
    qx, qy = dx / a, dy / b
    A = qx ** 2 + qy ** 2
    B = 2 * (px * qx + py * qy)
    C = px ** 2 + py ** 2 - 1.0
    return (-B + np.sqrt(B ** 2 - 4 * A * C)) / (2 * A)


def _evaluate_core(ident: Identity, ctrl: np.ndarray, u: np.ndarray, t: np.ndarray) -> np.ndarray:
    """Positions (B, N, 3) of parameter points (u, t) for B control vectors, before sticky gluing.

    Quantities that depend only on the angle around the mouth (lip line, lip height and fullness,
    roll angle, the contact shift) are computed once per distinct ``u`` and gathered to vertices.
    """
    uu, inv = np.unique(u, return_inverse=True)
    lip = _lip_line(ident, ctrl, uu)
    g = {k: v[:, inv] for k, v in lip.items()}   # (B, N) per vertex
    B = ctrl.shape[0]
    s = np.broadcast_to(t[None, :] / T_MOUTH, (B, u.size))
    outer = t[None, :] > T_MOUTH
    upper, cos, taper = g["upper"], g["cos"], g["taper"]
    h, f = g["h"], g["f"]
    side_L, side_R = np.clip(cos, 0, 1), np.clip(-cos, 0, 1)
    press, puff, pucker, funnel = (_c(ctrl, k) for k in ("press", "puff", "pucker", "funnel"))
    smile_side = _c(ctrl, "smile_L") * side_L + _c(ctrl, "smile_R") * side_R
    stretch_side = _c(ctrl, "stretch_L") * side_L + _c(ctrl, "stretch_R") * side_R
    lower = 1.0 - upper

    # lip cross-section profile (natural cubic spline through the knots, linear in h and f)
    Bs = _profile_basis(t / T_MOUTH)
    rho = (Bs @ _RHO_H)[None, :] * h + (Bs @ _RHO_C)[None, :]
    z_prof = (Bs @ _Z_F)[None, :] * f + (Bs @ _Z_C)[None, :]
    # compression bulges the skin just outside the lips
    bulge = np.exp(-((s - 0.70) / 0.10) ** 2) * (s < 1.0)
    z_prof = z_prof + 0.28 * press * ident.lip_softness * bulge * taper ** 0.5
    # a lip rolled in pushes the skin above it forward (the red lip is folded in behind it)
    skin_fold = np.exp(-((s - 0.66) / 0.09) ** 2) * (s < 1.0)
    z_prof = z_prof + 0.50 * ident.lip_softness * g["roll_in"] ** 1.5 * skin_fold * taper ** 0.5

    # rolling: rotate the lip part of the profile about the hinge at the vermilion border
    s_h = g["s_hinge"]
    ang = g["alpha"] * _roll_weight(s, s_h, ident.roll_curl)
    rho_b, z_b = g["rho_b"], g["z_b"]
    dr, dz = rho - rho_b, z_prof - z_b
    ca, sa = np.cos(ang), np.sin(ang)
    rho_r = rho_b + ca * dr - sa * dz
    z_prof = z_b + sa * dr + ca * dz
    # keep the lips in contact: shift the rolled lip so its innermost point returns to the lip line
    w_shift = 1 - _smoothstep(S_INNER + 0.08, S_BORDER + 0.10, s)
    rho = rho_r - g["rho_min"] * w_shift

    # sweep the profile along the mouth curve
    rx, ry = g["rx"], g["ry"]
    X = g["x_line"] + rho * rx
    Y = g["y_line"] + rho * ry
    d_out = np.maximum(rho - h, 0.0)            # distance beyond the vermilion border

    # outer face rings: continue from the mouth-region boundary to the face outline
    if np.any(outer):
        rho_end = h + _RHO_MOUTH_END
        x0 = ident.mouth_half_width * cos
        rho_edge = _face_outline_rho(x0, 0.0, rx, ry, ident)   # identity only: the outline does not move
        frac = np.clip((t[None, :] - T_MOUTH) / (1 - T_MOUTH), 0, 1)
        rho_o = rho_end + frac * (rho_edge - rho_end)
        follow = np.exp(-frac * 6.0)             # the outer rings follow the moving mouth curve with a falloff
        X = np.where(outer, (x0 + rho_o * rx) + follow * (g["x_line"] - x0), X)
        Y = np.where(outer, rho_o * ry + follow * g["y_line"], Y)
        z_prof = np.where(outer, 0.0, z_prof)
        d_out = np.where(outer, rho_o - h, d_out)
    Z = _face_height(X, Y, ident) + z_prof

    # mouth-region weights (1 on the lips, decaying over the skin) for field deformations
    m = np.exp(-d_out ** 2 / (2 * 0.9 ** 2))
    m_lip = np.where(s < S_BORDER + 0.05, 1.0, m)
    m_wide = np.exp(-d_out ** 2 / (2 * 2.0 ** 2))

    # forward motion: pucker, funnel, protrusion, puff; backward: smile, stretch
    jaw = _c(ctrl, "jaw_open")
    fwd = (0.95 * pucker * ident.pucker_style * (1 - 0.4 * jaw) + 0.70 * funnel + 0.18 * puff) * m_lip
    fwd = fwd + 0.55 * (upper * _c(ctrl, "protrude_upper") + lower * _c(ctrl, "protrude_lower")) * m_lip
    fwd = fwd - (0.40 * smile_side + 0.30 * stretch_side) * m * np.abs(cos)
    Z = Z + fwd
    # side-to-side mouth motion
    X = X + 0.85 * (_c(ctrl, "mouth_left") - _c(ctrl, "mouth_right")) * m_wide

    # cheek puff and smile cheek raise: fields around the mouth corners
    for sgn, sm in ((1.0, _c(ctrl, "smile_L")), (-1.0, _c(ctrl, "smile_R"))):
        cheek = np.exp(-((X - sgn * 3.6) ** 2 + (Y - 1.6) ** 2) / (2 * 1.6 ** 2))
        Y = Y + 0.45 * sm * cheek
        Z = Z + 0.30 * sm * cheek
        puff_field = np.exp(-((X - sgn * 3.4) ** 2 / (2 * 1.8 ** 2) + (Y + 0.5) ** 2 / (2 * 2.0 ** 2)))
        Z = Z + 1.05 * puff * puff_field
        X = X + sgn * 0.45 * puff * puff_field

    # jaw rotation of the lower face about the temporomandibular axis; the weight is 1 on the
    # lower lip and chin, 0 on the upper lip and above, blended through the mouth corners
    y_eff = np.where(outer, Y, np.maximum(rho, 0.35) * ry)
    w_jaw = _smoothstep(0.15, -0.45, y_eff) * (1 - _smoothstep(4.5, 7.0, np.abs(X)))
    return _rotate_jaw(np.stack([X, Y, Z], axis=-1), ctrl, w_jaw)


def _lip_line(ident: Identity, ctrl: np.ndarray, u: np.ndarray) -> dict:
    """Per-angle quantities (B, U) of the mouth curve for distinct parameters ``u`` (U,)."""
    B = ctrl.shape[0]
    theta = 2 * np.pi * u[None, :]
    sin, cos = np.sin(theta) * np.ones((B, 1)), np.cos(theta) * np.ones((B, 1))
    upper = (sin > 0).astype(np.float64)
    lower = 1.0 - upper
    side_L, side_R = np.clip(cos, 0, 1), np.clip(-cos, 0, 1)   # toward the subject's left (+x) / right corner
    taper = np.abs(sin)
    jaw, pucker, funnel = _c(ctrl, "jaw_open"), _c(ctrl, "pucker"), _c(ctrl, "funnel")
    press, puff = _c(ctrl, "press"), _c(ctrl, "puff")
    gain = 1 + ident.asymmetry * cos            # person-specific left/right imbalance
    smile_side = (_c(ctrl, "smile_L") * side_L + _c(ctrl, "smile_R") * side_R) * gain
    stretch_side = (_c(ctrl, "stretch_L") * side_L + _c(ctrl, "stretch_R") * side_R) * gain
    frown_side = (_c(ctrl, "frown_L") * side_L + _c(ctrl, "frown_R") * side_R) * gain
    smirk_side = (_c(ctrl, "smirk_L") * side_L + _c(ctrl, "smirk_R") * side_R) * gain
    soft = ident.lip_softness

    # mouth curve (lip line) and lip dimensions, modified by the expression
    # an open jaw widens the pucker into an "O": the narrowing is not additive in pucker and jaw
    W = ident.mouth_half_width * (1 - 0.36 * pucker * (2 - ident.pucker_style) * (1 - 0.45 * jaw) - 0.24 * funnel) * (1 + 0.10 * (stretch_side + smile_side) ** 2)
    x_line = W * cos
    bow = ident.cupid_bow * (np.exp(-(np.abs(x_line) - 0.55) ** 2 / 0.08) - 0.7 * np.exp(-x_line ** 2 / 0.04))
    h_side = upper * (ident.upper_height + bow) + lower * ident.lower_height
    # A rolled-in lip is not the same lip turned: its red part disappears into the mouth, the lip
    # thins and flattens against the teeth; a rolled-out lip everts and fills. How much depends on
    # the person (softness, curl) and grows faster than linearly: a linear blendshape model, built on
    # the generic identity, cannot follow this change of *shape* (only of position).
    roll_in_amt = upper * _c(ctrl, "roll_in_upper") + lower * _c(ctrl, "roll_in_lower")
    roll_out_amt = upper * _c(ctrl, "roll_out_upper") + lower * _c(ctrl, "roll_out_lower")
    curl = 0.5 + 0.5 * ident.roll_curl
    thin_roll = 1 - 0.70 * soft * curl * roll_in_amt ** 1.5 + 0.20 * soft * roll_out_amt ** 1.5
    thin = 1 - 0.32 * stretch_side - 0.22 * smile_side - 0.30 * press * soft + 0.30 * pucker
    h = h_side * thin * thin_roll * (0.08 + 0.92 * taper ** 0.5)   # the commissure keeps a little thickness
    f_side = upper * ident.upper_fullness + lower * ident.lower_fullness
    # a kiss bunches the lips: the pout grows with the lip's own fullness (identity x expression)
    f = f_side * np.maximum(1 - 0.70 * press * soft - 0.35 * stretch_side + 0.75 * pucker + 0.15 * puff
                            - 0.90 * soft * curl * roll_in_amt ** 1.5 + 0.45 * soft * roll_out_amt ** 1.5, 0.12)
    f = f * taper ** 0.7

    # opening of the lip lines that is not jaw rotation (funnel, speech raisers / depressors)
    raise_side = (_c(ctrl, "upper_raise_L") * np.exp(-(x_line - 0.9) ** 2 / 0.9)
                  + _c(ctrl, "upper_raise_R") * np.exp(-(x_line + 0.9) ** 2 / 0.9))
    depress_side = (_c(ctrl, "lower_depress_L") * np.exp(-(x_line - 0.9) ** 2 / 0.9)
                    + _c(ctrl, "lower_depress_R") * np.exp(-(x_line + 0.9) ** 2 / 0.9))
    round_open = funnel * taper ** 0.35
    y_line = (upper * (0.30 * round_open + 0.42 * raise_side + 0.12 * jaw * taper)
              - lower * (0.40 * round_open + 0.45 * depress_side))
    # corners: smile up/out, frown down, smirk one-sided up and sideways; pucker rounds the mouth
    y_line = y_line + (0.55 * smile_side - 0.50 * frown_side + 0.45 * smirk_side) * cos ** 2
    x_line = x_line + (0.35 * smile_side + 0.10 * frown_side) * cos * np.abs(cos)
    x_line = x_line + 0.45 * (_c(ctrl, "smirk_L") - _c(ctrl, "smirk_R")) * (1 - 0.5 * taper)
    y_line = y_line + 0.25 * pucker * (upper - lower) * taper ** 2

    # roll angle of the lip cross-section (positive = rolling in)
    roll_in = upper * _c(ctrl, "roll_in_upper") + lower * _c(ctrl, "roll_in_lower")
    roll_out = (upper * _c(ctrl, "roll_out_upper") + lower * _c(ctrl, "roll_out_lower")
                + 0.55 * pucker * ident.pucker_style ** 2 + 0.65 * funnel
                + 0.25 * (upper * _c(ctrl, "protrude_upper") + lower * _c(ctrl, "protrude_lower")))
    roll_out = np.minimum(roll_out, 1.0)
    # an open jaw stretches the lips over the teeth and limits how far they roll
    alpha = (ROLL_IN_MAX * roll_in - ROLL_OUT_MAX * roll_out) * np.minimum(1.0, 2.5 * taper)
    alpha = alpha * ((taper + 0.05) / 1.05) ** ident.roll_focus   # person-specific: even vs. centred rolling
    alpha = alpha * ident.roll_gain * gain * (1 - 0.35 * jaw)
    # the hinge sits at the vermilion border, shifted per person along the profile
    s_hinge = S_BORDER + ident.roll_hinge
    bh = _profile_basis(np.array([s_hinge]))[0]
    rho_b = (bh @ _RHO_H) * h + (bh @ _RHO_C)
    z_b = (bh @ _Z_F) * f + (bh @ _Z_C)
    rho_min = _innermost_rho(alpha, h, f, rho_b, z_b, s_hinge, ident.roll_curl)

    nx, ny = 0.6 * cos, sin
    nrm = np.sqrt(nx ** 2 + ny ** 2)
    return dict(upper=upper, cos=cos, sin=sin, taper=taper, h=h, f=f, x_line=x_line, y_line=y_line,
                roll_in=roll_in_amt,
                alpha=alpha, rho_min=rho_min, rho_b=rho_b, z_b=z_b, rx=nx / nrm, ry=ny / nrm,
                s_hinge=np.full_like(h, s_hinge))


def _roll_weight(s, s_h, curl):
    """Fraction of the roll angle applied at profile parameter s (hinge at s_h)."""
    w_rot = 1 - _smoothstep(s_h - 0.06, s_h + 0.10, s)
    # curl: the rotation grows from the hinge toward the free lip edge (and stays on the mucosa)
    w_curl = w_rot * np.clip((s_h - s) / (s_h - S_INNER), 0.0, 1.0) * 2.0
    return (1 - curl) * w_rot + curl * w_curl


def _innermost_rho(alpha, h, f, rho_b, z_b, s_h, curl):
    """Smallest rho (B, U) of the lip profile rolled about its hinge, by dense sampling of s."""
    ss = np.linspace(0.0, S_INNER + 0.12, 24)
    ang = alpha[None] * _roll_weight(ss, s_h, curl)[:, None, None]
    ca, sa = np.cos(ang), np.sin(ang)
    Bs = _profile_basis(ss)
    rho_k = (Bs @ _RHO_H)[:, None, None] * h[None] + (Bs @ _RHO_C)[:, None, None]
    z_k = (Bs @ _Z_F)[:, None, None] * f[None] + (Bs @ _Z_C)[:, None, None]
    rho_r = rho_b[None] + ca * (rho_k - rho_b[None]) - sa * (z_k - z_b[None])
    return rho_r.min(axis=0)


def evaluate(ident: Identity, ctrl: np.ndarray, topo: Topology) -> np.ndarray:
    """Face-space positions (B, N, 3) in cm of the topology's vertices for B control vectors (B, 26).

    Sticky lips are applied last: over a central interval of the mouth whose width shrinks as the
    jaw opens, the upper and lower lip contact zones are pulled together toward their midpoint.
    """
    ctrl = check_controls(ctrl)
    P = _evaluate_core(ident, ctrl, topo.u, topo.t)
    sticky = ctrl[:, CONTROL_INDEX["sticky"]]
    if np.any(sticky > 0):
        P = P + _sticky_displacement(ident, ctrl, topo.u, topo.t)
    return P


def _sticky_displacement(ident, ctrl, u, t):
    # contact points of this lip (u, S_INNER) and of the opposite lip at the same x (1 - u, S_INNER)
    n = u.size
    t_in = np.full(n, S_INNER * T_MOUTH)
    both = _evaluate_core(ident, ctrl, np.concatenate([u, np.mod(1.0 - u, 1.0)]), np.concatenate([t_in, t_in]))
    own, partner = both[:, :n], both[:, n:]
    jaw = ctrl[:, CONTROL_INDEX["jaw_open"]][:, None]
    sticky = ctrl[:, CONTROL_INDEX["sticky"]][:, None]
    x_rel = np.cos(2 * np.pi * u)[None, :]
    half_width = np.maximum((0.90 - 0.50 * jaw) * ident.lip_softness, 0.06)
    kappa = sticky * (1 - _smoothstep(0.6 * half_width, half_width, np.abs(x_rel)))
    s = t[None, :] / T_MOUTH
    w_glue = np.where(s <= S_INNER + 0.08, 1.0, 1 - _smoothstep(S_INNER + 0.08, S_BORDER + 0.06, s))
    w_glue = w_glue * (s <= 1.0)
    return 0.5 * (kappa * w_glue)[..., None] * (partner - own)


# --- props (render-only): teeth, tongue, cavity, eyes ------------------------
def _sphere(n_lat: int, n_lon: int):
    lat = np.linspace(0, np.pi, n_lat)
    lon = np.linspace(0, 2 * np.pi, n_lon, endpoint=False)
    LA, LO = np.meshgrid(lat, lon, indexing="ij")
    V = np.stack([np.sin(LA) * np.cos(LO), np.cos(LA), np.sin(LA) * np.sin(LO)], -1).reshape(-1, 3)
    F = []
    for a in range(n_lat - 1):
        for b in range(n_lon):  # small static prop meshes: built once, not on a hot path
            i0, i1 = a * n_lon + b, a * n_lon + (b + 1) % n_lon
            j0, j1 = (a + 1) * n_lon + b, (a + 1) * n_lon + (b + 1) % n_lon
            F += [[i0, j0, i1], [i1, j0, j1]]
    return V, np.array(F, np.int32)[:, ::-1].copy()   # outward normals


def props(ident: Identity, ctrl: np.ndarray) -> list[tuple[np.ndarray, np.ndarray, str]]:
    """Render-only meshes per frame: list of (V (B, n, 3), F, label name) in face space.

    Upper teeth are fixed to the skull; lower teeth and tongue follow the jaw; a dark cavity
    closes the mouth from behind; eyeballs sit in the sockets (for the inter-ocular distance).
    """
    ctrl = check_controls(ctrl)
    B = ctrl.shape[0]
    out = []
    W = ident.mouth_half_width
    # teeth: a band along an arch behind the lips
    phi = np.linspace(np.deg2rad(25), np.deg2rad(155), 28)
    arch_x = 0.78 * W * np.cos(phi)
    arch_z = _face_height(arch_x, np.zeros_like(arch_x), ident) - 0.85 - 1.6 * (1 - np.sin(phi)) ** 1.5
    for yy, jawed in ((np.array([0.55, -0.42]), False), (np.array([-0.30, -1.05]), True)):
        V = np.stack([np.repeat(arch_x[None], 2, 0), yy[:, None] * np.ones_like(arch_x)[None],
                      np.repeat(arch_z[None], 2, 0)], -1).reshape(-1, 3)
        n = arch_x.size
        F = np.array([[k, k + n, k + 1] for k in range(n - 1)] + [[k + 1, k + n, k + n + 1] for k in range(n - 1)],
                     np.int32)
        Vb = np.repeat(V[None], B, 0)
        if jawed:
            Vb = _rotate_jaw(Vb, ctrl)
        out.append((Vb, F, "teeth"))
    # tongue: a flattened ellipsoid on the floor of the mouth, following the jaw
    Vs, Fs = _sphere(9, 16)
    tongue = Vs * np.array([1.5, 0.45, 2.2]) + np.array([0.0, -1.0, arch_z.max() - 2.6])
    out.append((_rotate_jaw(np.repeat(tongue[None], B, 0), ctrl), Fs, "tongue"))
    # cavity: a large dark half-shell behind the lips catching every ray through the mouth opening
    cav = Vs * np.array([W + 0.8, 2.6, 3.5]) + np.array([0.0, -0.4, arch_z.max() - 3.2])
    out.append((np.repeat(cav[None], B, 0), Fs[:, ::-1].copy(), "mouth_interior"))
    # eyes
    for ex, ey in EYE_CENTRES:
        x = ex * ident.face_width
        zc = _face_height(np.array(x), np.array(ey), ident) - 0.75
        eye = Vs * 1.15 + np.array([x, ey, float(zc)])
        out.append((np.repeat(eye[None], B, 0), Fs, "eye"))
    return out


def _rotate_jaw(V, ctrl, weight=None):
    """Rotate points (B, n, 3) about the jaw axis by the jaw-open angle times ``weight`` (B, n) or 1."""
    phi = (JAW_MAX * ctrl[:, CONTROL_INDEX["jaw_open"]])[:, None]
    if weight is not None:
        phi = phi * weight
    dy, dz = V[..., 1] - JAW_PIVOT[1], V[..., 2] - JAW_PIVOT[2]
    cp, sp = np.cos(phi), np.sin(phi)
    out = V.copy()
    out[..., 1] = JAW_PIVOT[1] + cp * dy - sp * dz   # opening moves the chin down and back
    out[..., 2] = JAW_PIVOT[2] + sp * dy + cp * dz
    return out


# --- landmarks ----------------------------------------------------------------
def landmark_params(ident: Identity | None = None) -> np.ndarray:
    """(68, 2) (u, t) parameters of the 68 iBUG landmarks as fixed surface points.

    The jaw line, brows, nose and eyes are fixed points on the face; the outer lip landmarks
    (48-59) lie on the vermilion border; the inner lip landmarks (60-67) lie on the inner lip edge
    *of the neutral* (a detector instead finds the visible inner contour: see
    :mod:`liplab.synth.landmarks`).
    """
    t_out = lambda frac: T_MOUTH + (1 - T_MOUTH) * frac  # noqa: E731
    p = np.zeros((68, 2))
    # 0-16 jaw line: from the subject's right temple (image left) down around the chin to the left
    ang = np.linspace(np.deg2rad(168), np.deg2rad(12), 17)  # angle of the planar direction from the mouth
    # u such that the radial direction points along -sin... use angles below the mouth: theta in (pi, 2pi)
    theta = np.pi + (np.pi - ang)  # 168deg -> 192deg (right side), 12deg -> 348deg (left side)
    p[0:17, 0] = np.mod(theta / (2 * np.pi), 1.0)
    p[0:17, 1] = t_out(0.97)
    # brows 17-21 (right), 22-26 (left); eyes 36-41, 42-47; nose 27-35: parametric directions
    def at(theta_deg, frac):
        return [np.mod(np.deg2rad(theta_deg) / (2 * np.pi), 1.0), t_out(frac)]
    brow_r = [at(a, f) for a, f in ((133, 0.70), (123, 0.73), (113, 0.76), (104, 0.77), (97, 0.76))]
    brow_l = [at(180 - a, f) for a, f in ((97, 0.76), (104, 0.77), (113, 0.76), (123, 0.73), (133, 0.70))]
    p[17:22], p[22:27] = brow_r, brow_l
    p[27:31] = [at(90, f) for f in (0.56, 0.47, 0.38, 0.30)]
    p[31:36] = [at(a, 0.17) for a in (112, 101, 90, 79, 68)]
    eye_r = [at(a, f) for a, f in ((127, 0.60), (118, 0.63), (110, 0.63), (103, 0.58), (110, 0.565), (118, 0.565))]
    eye_l = [at(180 - a, f) for a, f in ((103, 0.58), (110, 0.63), (118, 0.63), (127, 0.60), (118, 0.565),
                                        (110, 0.565))]
    p[36:42], p[42:48] = eye_r, eye_l
    # outer lip 48-59: right corner, upper lip toward the left corner, lower lip back
    outer_u = [0.5, 0.42, 0.33, 0.25, 0.17, 0.08, 0.0, 0.92, 0.83, 0.75, 0.67, 0.58]
    p[48:60, 0] = outer_u
    p[48:60, 1] = S_BORDER * T_MOUTH
    inner_u = [0.5, 0.36, 0.25, 0.14, 0.0, 0.86, 0.75, 0.64]
    p[60:68, 0] = inner_u
    p[60:68, 1] = S_INNER * T_MOUTH
    return p


def evaluate_points(ident: Identity, ctrl: np.ndarray, params: np.ndarray) -> np.ndarray:
    """Face-space positions (B, P, 3) of arbitrary (u, t) parameter points (e.g. landmarks)."""
    ctrl = check_controls(ctrl)
    u, t = params[:, 0], params[:, 1]
    P = _evaluate_core(ident, ctrl, u, t)
    if np.any(ctrl[:, CONTROL_INDEX["sticky"]] > 0):
        P = P + _sticky_displacement(ident, ctrl, u, t)
    return P
