"""The belt routing graph and the structure matrix derived from it (paper §III, eq. 2-3, Table I).

Vertices are bodies (0 = ground); every other body has one bearing (solid edge): the body it turns on
and an axis label. The unknowns are the bearing angles gamma_b (body b relative to its bearing body).
On "pitch" axes (normal to the planar schematic) angles add, so the relative angle of two bodies is a
difference of their planar angles phi (sums of pitch bearing angles from ground); coaxial relations
(eq. 3) hold by construction. Equations:

* each belt between wheels a, b held by carrier c (fundamental circuit (a, b)(c), eq. 2):
  n_a (phi_a - phi_c) = n_b (phi_b - phi_c)          (open belt: both wheels turn alike)
* each bevel differential with inputs i1, i2 on carrier c, cage k and output o (loop closures):
  gamma_k = (phi_i1 - phi_c + phi_i2 - phi_c) / 2
  gamma_o = (n_in / n_out) (phi_i1 - phi_c - (phi_i2 - phi_c)) / 2
* the joint angles: gamma of each joint body = theta_i.

Solving this square linear system for all gamma with theta as input gives mu = S theta, mu_j being
the bearing angle of motor body j. It works for any routing in the same format.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..errors import ConfigError
from .schema import Context


@dataclass
class BeltGraph:
    axes: dict            # label -> "pitch" | "roll"
    bearings: dict        # body -> (on_body, axis label)
    belts: list           # (a, b, n_a, n_b, carrier)
    bevels: list          # (carrier, i1, i2, cage, output, n_in, n_out)
    motor_bodies: list
    joint_bodies: list
    ctx: Context | None = None

    @classmethod
    def from_config(cls, section, ctx: Context | None = None) -> "BeltGraph":
        """Build from the ``transmission`` section (a TransmissionConfig), checking every reference it makes."""
        ctx = ctx or Context("<transmission>", {})
        base = ("transmission",)
        bearings = {}
        for body, b in section.bodies.items():
            if b.axis not in section.axes:
                raise ctx.error(base + ("bodies", str(body), "axis"),
                                f"unknown axis {b.axis!r}; axes are {sorted(section.axes)}")
            if b.on_body != 0 and b.on_body not in section.bodies:
                raise ctx.error(base + ("bodies", str(body), "on_body"), f"unknown body {b.on_body}")
            bearings[body] = (b.on_body, b.axis)
        known = set(bearings) | {0}

        def need(body, path, what="body"):
            if body not in known:
                raise ctx.error(base + path, f"unknown {what} {body}; bodies are {sorted(known)}")

        belts = []
        for i, belt in enumerate(section.belts):
            (a, b), (na, nb), c = belt.wheels, belt.teeth, belt.carrier
            for body in (a, b, c):
                need(body, ("belts", i))
            belts.append((a, b, na, nb, c))
        bevels = []
        for i, d in enumerate(section.bevel_differentials):
            for body in (d.carrier, *d.inputs, d.cage, d.output):
                need(body, ("bevel_differentials", i))
            bevels.append((d.carrier, d.inputs[0], d.inputs[1], d.cage, d.output,
                           d.teeth_input, d.teeth_output))
        for key in ("motor_bodies", "joint_bodies"):
            for i, body in enumerate(getattr(section, key)):
                need(body, (key, i))
        graph = cls(dict(section.axes), bearings, belts, bevels, list(section.motor_bodies),
                    list(section.joint_bodies), ctx)
        graph._check_tree()
        return graph

    def _check_tree(self):
        for body in self.bearings:
            seen, b = set(), body
            while b != 0:
                if b in seen:
                    raise self.ctx.error(("transmission", "bodies", str(body), "on_body"),
                                         "bearings form a cycle; every body must lead back to ground 0")
                seen.add(b)
                b = self.bearings[b][0]

    # -- planar angles as rows over the bearing unknowns ---------------------------------------
    def _index(self):
        return {body: k for k, body in enumerate(sorted(self.bearings))}

    def planar_angle_row(self, body: int) -> np.ndarray:
        """Coefficients of phi_body over the gamma unknowns: the sum of pitch bearings up to ground."""
        idx = self._index()
        row = np.zeros(len(idx))
        b = body
        while b != 0:
            on, axis = self.bearings[b]
            if self.axes[axis] == "pitch":
                row[idx[b]] += 1.0
            b = on
        return row

    def _relative_row(self, body: int, carrier: int, where: tuple) -> np.ndarray:
        """phi_body - phi_carrier (planar): both bodies must turn on pitch axes."""
        for b in (body, carrier):
            if b != 0 and self.axes[self.bearings[b][1]] != "pitch":
                raise self.ctx.error(("transmission",) + where,
                                     f"body {b} turns on a roll axis: belts and bevel inputs need pitch axes")
        return self.planar_angle_row(body) - self.planar_angle_row(carrier)

    def structure_matrix(self) -> np.ndarray:
        """S with mu = S theta, from the linear system of belts, bevels and joint definitions."""
        idx = self._index()
        n = len(idx)
        rows, rhs_cols = [], []
        for i, (a, b, na, nb, c) in enumerate(self.belts):
            rows.append(na * self._relative_row(a, c, ("belts", i)) - nb * self._relative_row(b, c, ("belts", i)))
            rhs_cols.append(None)
        for i, (c, i1, i2, cage, out, n_in, n_out) in enumerate(self.bevels):
            r1 = self._relative_row(i1, c, ("bevel_differentials", i))
            r2 = self._relative_row(i2, c, ("bevel_differentials", i))
            row = -0.5 * (r1 + r2)
            row[idx[cage]] += 1.0
            rows.append(row)
            rhs_cols.append(None)
            row = -0.5 * (n_in / n_out) * (r1 - r2)
            row[idx[out]] += 1.0
            rows.append(row)
            rhs_cols.append(None)
        for j, body in enumerate(self.joint_bodies):
            row = np.zeros(n)
            row[idx[body]] = 1.0
            rows.append(row)
            rhs_cols.append(j)
        A = np.array(rows)
        n_theta = len(self.joint_bodies)
        B = np.zeros((len(rows), n_theta))
        for r, j in enumerate(rhs_cols):
            if j is not None:
                B[r, j] = 1.0
        if A.shape[0] != n:
            raise self.ctx.error(("transmission",),
                                 f"the routing gives {A.shape[0]} equations (belts, bevel closures, joints) "
                                 f"for {n} bearing angles: the graph is {'over' if A.shape[0] > n else 'under'}-"
                                 "determined; check belts and bevel_differentials")
        if np.linalg.matrix_rank(A) < n:
            raise self.ctx.error(("transmission",),
                                 "the routing leaves some bearing angles undetermined (the belt and bevel "
                                 "equations are dependent); check which bodies each belt connects")
        gamma_of_theta = np.linalg.solve(A, B)          # gamma = G theta
        S = gamma_of_theta[[idx[m] for m in self.motor_bodies], :]
        if S.shape[0] != S.shape[1] or abs(np.linalg.det(S)) < 1e-9 * max(1.0, np.abs(S).max()) ** len(S):
            raise self.ctx.error(("transmission", "motor_bodies"),
                                 f"the structure matrix is singular (det = {np.linalg.det(S):.3g}): the motors "
                                 f"cannot move every joint independently; S = {np.round(S, 6).tolist()}")
        return S
