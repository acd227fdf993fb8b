// Compiled inner loops of the iLQR (beltarmd/planning/kernels.py is the Python side and the reference).
//
// The arm is a serial chain of revolute joints (Pinocchio's RX / RY / RZ / RevoluteUnaligned), given as
// flat arrays taken from the Pinocchio model (kernels.chain_of): per joint its placement in the parent's
// frame, its axis, its body's spatial inertia (mass, centre of mass, rotational inertia at the centre of
// mass) and its armature; gravity. The dynamics follow Pinocchio's conventions (spatial vectors
// [linear; angular] in each joint's frame): RNEA, the joint-space inertia by the composite rigid bodies
// (CRBA), a = M^-1 (tau - b); the derivatives of a by the implicit function theorem,
// da/d[q, v] = -M^-1 dRNEA(q, v, a)/d[q, v], the RNEA differentiated by forward-mode dual numbers (exact,
// as Pinocchio's computeABADerivatives; each joint's rotation carries its one partial, dR_i/dq_i),
// da/dtau = M^-1. The arm's 4 joints are a compile-time size (every loop over the joints unrolled); other
// chains run the same code with the size at run time.
//
// Entry points (plain C, called through ctypes with C-contiguous float64 arrays):
//   bk_rollout      the iLQR forward pass: RK4 with zero-order hold over all knots, u = offset + K x,
//                   controls outside the motor box projected in the metric of the knot's Q_uu or clipped
//   bk_derivatives  [A B] of every RK4 step (the chain rule through the four stages)
//   bk_backward     the Riccati backward pass on stacked stage models, with the box-constrained policy
//   bk_box_qp       the 4-variable box QP of both (exact: the active set by enumeration)
//   bk_loss_cost    the goal planner's cost (cost.MotorLossCost) and its stage matrices
// No Python objects are touched: the module init exists only so that setuptools builds it as an extension.
#include <Python.h>

#pragma GCC diagnostic ignored "-Wmaybe-uninitialized"   // the arrays' entries past the chain's joints

#include <cmath>
#include <cstring>

namespace {

constexpr int MAXJ = 8;       // joints at most
constexpr int ND = 16;        // dual partials at most (2 * MAXJ)
constexpr int JOINT_DOUBLES = 30;  // per joint: type, axis 3, R 9, p 3, mass, c 3, I 9, armature

// ------------------------------------------------------------------ dual numbers (value + n partials)
template <int N>
struct Dual {
  double v;
  double d[N];
  Dual() {}   // uninitialised, as a double
  Dual(double x) : v(x) { std::memset(d, 0, sizeof(d)); }  // NOLINT: implicit from a constant
};
template <int N> inline Dual<N> operator+(const Dual<N>& a, const Dual<N>& b) {
  Dual<N> r; r.v = a.v + b.v; for (int i = 0; i < N; ++i) r.d[i] = a.d[i] + b.d[i]; return r; }
template <int N> inline Dual<N> operator-(const Dual<N>& a, const Dual<N>& b) {
  Dual<N> r; r.v = a.v - b.v; for (int i = 0; i < N; ++i) r.d[i] = a.d[i] - b.d[i]; return r; }
template <int N> inline Dual<N> operator*(const Dual<N>& a, const Dual<N>& b) {
  Dual<N> r; r.v = a.v * b.v; for (int i = 0; i < N; ++i) r.d[i] = a.d[i] * b.v + a.v * b.d[i]; return r; }
template <int N> inline Dual<N> operator*(double a, const Dual<N>& b) {
  Dual<N> r; r.v = a * b.v; for (int i = 0; i < N; ++i) r.d[i] = a * b.d[i]; return r; }
template <int N> inline Dual<N> operator-(double a, const Dual<N>& b) { return Dual<N>(a) - b; }
template <int N> inline Dual<N> operator-(const Dual<N>& a, double b) { return a - Dual<N>(b); }
template <int N> inline Dual<N> operator+(double a, const Dual<N>& b) { return Dual<N>(a) + b; }
template <int N> inline Dual<N> operator+(const Dual<N>& a, double b) { return a + Dual<N>(b); }
template <int N> inline Dual<N> operator*(const Dual<N>& a, double b) { return b * a; }
template <int N> inline Dual<N>& operator+=(Dual<N>& a, const Dual<N>& b) {
  a.v += b.v; for (int i = 0; i < N; ++i) a.d[i] += b.d[i]; return a; }
template <int N> inline Dual<N> sin(const Dual<N>& a) {
  Dual<N> r; r.v = std::sin(a.v); double c = std::cos(a.v); for (int i = 0; i < N; ++i) r.d[i] = c * a.d[i]; return r; }
template <int N> inline Dual<N> cos(const Dual<N>& a) {
  Dual<N> r; r.v = std::cos(a.v); double s = -std::sin(a.v); for (int i = 0; i < N; ++i) r.d[i] = s * a.d[i]; return r; }
using std::sin;
using std::cos;

// ------------------------------------------------------------------ the chain
struct Joint {
  int type;           // 0 RX, 1 RY, 2 RZ, 3 revolute about axis
  double axis[3];
  double R[9];        // placement in the parent joint's frame (row-major)
  double p[3];
  double mass, c[3], I[9];   // body inertia in the joint frame: I at the centre of mass
  double armature;
};

struct Chain {
  int n;
  Joint j[MAXJ];
  double gravity[3];   // linear gravity (m/s^2), world frame (the base joint's parent frame)
};

// the chain's joint count: NJ when the caller's template fixes it (the compiler then unrolls every loop over
// the joints: the arm's 4), else the chain's own (NJ = 0)
template <int NJ> inline int joints(const Chain& ch) { return NJ ? NJ : ch.n; }

bool parse_chain(const double* buf, int n, Chain* ch) {
  if (n < 1 || n > MAXJ) return false;
  ch->n = n;
  for (int i = 0; i < n; ++i) {
    const double* b = buf + JOINT_DOUBLES * i;
    Joint& J = ch->j[i];
    J.type = static_cast<int>(b[0]);
    std::memcpy(J.axis, b + 1, 3 * sizeof(double));
    std::memcpy(J.R, b + 4, 9 * sizeof(double));
    std::memcpy(J.p, b + 13, 3 * sizeof(double));
    J.mass = b[16];
    std::memcpy(J.c, b + 17, 3 * sizeof(double));
    std::memcpy(J.I, b + 20, 9 * sizeof(double));
    J.armature = b[29];
  }
  std::memcpy(ch->gravity, buf + JOINT_DOUBLES * n, 3 * sizeof(double));
  return true;
}

template <class A, class T> inline void cross(const A* a, const T* b, T* r) {   // A: T, or a constant's double
  T x = a[1] * b[2] - a[2] * b[1], y = a[2] * b[0] - a[0] * b[2], z = a[0] * b[1] - a[1] * b[0];
  r[0] = x; r[1] = y; r[2] = z;
}

// the joint's rotation by q as Pinocchio builds it, times the placement's: liMi.R = R_placement R_joint(q)
template <class T> void joint_rotation(const Joint& J, const T& q, T* R) {
  T s = sin(q), c = cos(q);
  T Rj[9];
  if (J.type == 0) {
    Rj[0] = 1.0; Rj[1] = 0.0; Rj[2] = 0.0; Rj[3] = 0.0; Rj[4] = c; Rj[5] = 0.0 - s; Rj[6] = 0.0; Rj[7] = s; Rj[8] = c;
  } else if (J.type == 1) {
    Rj[0] = c; Rj[1] = 0.0; Rj[2] = s; Rj[3] = 0.0; Rj[4] = 1.0; Rj[5] = 0.0; Rj[6] = 0.0 - s; Rj[7] = 0.0; Rj[8] = c;
  } else if (J.type == 2) {
    Rj[0] = c; Rj[1] = 0.0 - s; Rj[2] = 0.0; Rj[3] = s; Rj[4] = c; Rj[5] = 0.0; Rj[6] = 0.0; Rj[7] = 0.0; Rj[8] = 1.0;
  } else {   // Rodrigues as Pinocchio's toRotationMatrix: c I + s [a]x + (1 - c) a a^T
    const double* a = J.axis;
    T omc = T(1.0) - c;
    for (int r = 0; r < 3; ++r)
      for (int k = 0; k < 3; ++k) Rj[3 * r + k] = (a[r] * a[k]) * omc;
    Rj[0] += c; Rj[4] += c; Rj[8] += c;
    Rj[1] += (0.0 - a[2]) * s; Rj[2] += a[1] * s; Rj[3] += a[2] * s;
    Rj[5] += (0.0 - a[0]) * s; Rj[6] += (0.0 - a[1]) * s; Rj[7] += a[0] * s;
  }
  for (int r = 0; r < 3; ++r)
    for (int k = 0; k < 3; ++k)
      R[3 * r + k] = J.R[3 * r] * Rj[k] + J.R[3 * r + 1] * Rj[3 + k] + J.R[3 * r + 2] * Rj[6 + k];
}

template <class T> struct Pose { T R[MAXJ][9]; };

// The pose differentiated in q: R_i(q_i) depends on its own joint's angle only, so each rotation carries
// the one partial dR_i/dq_i (a dual rotation would carry 2n, all but one zero)
struct PoseDq { double R[MAXJ][9], dR[MAXJ][9]; };
struct RotDq { const double* R; const double* dR; int i; };   // R and its partial in q_i

inline const double* rotation_of(const Pose<double>& P, int i) { return P.R[i]; }
inline RotDq rotation_of(const PoseDq& P, int i) { return {P.R[i], P.dR[i], i}; }

template <int NJ, class T> void pose_of(const Chain& ch, const T* q, Pose<T>* P) {
  for (int i = 0; i < joints<NJ>(ch); ++i) joint_rotation(ch.j[i], q[i], P->R[i]);
}

template <int NJ> void pose_dq_of(const Chain& ch, const double* q, PoseDq* P) {
  for (int i = 0; i < joints<NJ>(ch); ++i) {
    Dual<1> qi(q[i]), R[9];
    qi.d[0] = 1.0;
    joint_rotation(ch.j[i], qi, R);
    for (int k = 0; k < 9; ++k) { P->R[i][k] = R[k].v; P->dR[i][k] = R[k].d[0]; }
  }
}

// x' = R^T x
template <class A, class T> inline void rot_t(const A* R, const T* x, T* y) {
  T a = R[0] * x[0] + R[3] * x[1] + R[6] * x[2];
  T b = R[1] * x[0] + R[4] * x[1] + R[7] * x[2];
  T c = R[2] * x[0] + R[5] * x[1] + R[8] * x[2];
  y[0] = a; y[1] = b; y[2] = c;
}
template <class A, class T> inline void rot(const A* R, const T* x, T* y) {
  T a = R[0] * x[0] + R[1] * x[1] + R[2] * x[2];
  T b = R[3] * x[0] + R[4] * x[1] + R[5] * x[2];
  T c = R[6] * x[0] + R[7] * x[1] + R[8] * x[2];
  y[0] = a; y[1] = b; y[2] = c;
}
// the same for a rotation of a PoseDq: the constant part, plus dR_i (x's value) in partial i
template <int N> inline void rot_t(const RotDq& R, const Dual<N>* x, Dual<N>* y) {
  rot_t(R.R, x, y);
  for (int c = 0; c < 3; ++c) y[c].d[R.i] += R.dR[c] * x[0].v + R.dR[3 + c] * x[1].v + R.dR[6 + c] * x[2].v;
}
template <int N> inline void rot(const RotDq& R, const Dual<N>* x, Dual<N>* y) {
  rot(R.R, x, y);
  for (int r = 0; r < 3; ++r) y[r].d[R.i] += R.dR[3 * r] * x[0].v + R.dR[3 * r + 1] * x[1].v + R.dR[3 * r + 2] * x[2].v;
}

// RNEA: tau = M(q) a + C(q, v) v + g(q) (+ armature a)
template <int NJ, class T, class PoseT>
void rnea(const Chain& ch, const PoseT& P, const T* v, const T* a, T* tau) {
  const int n = joints<NJ>(ch);
  T vl[MAXJ][3], w[MAXJ][3], al[MAXJ][3], aw[MAXJ][3], f[MAXJ][3], m[MAXJ][3];
  T pv[3] = {0.0, 0.0, 0.0}, pw[3] = {0.0, 0.0, 0.0}, pal[3], paw[3] = {0.0, 0.0, 0.0};
  for (int k = 0; k < 3; ++k) pal[k] = T(-ch.gravity[k]);
  for (int i = 0; i < n; ++i) {
    const Joint& J = ch.j[i];
    const auto R = rotation_of(P, i);
    T t[3];
    // inverse action of liMi = (R, p) on the parent's motion: w' = R^T w, v' = R^T (v - p x w)
    {
      T pxw[3]; const double* pc = J.p;
      cross(pc, pw, pxw);
      for (int k = 0; k < 3; ++k) t[k] = pv[k] - pxw[k];
      rot_t(R, t, vl[i]);
      rot_t(R, pw, w[i]);
      for (int k = 0; k < 3; ++k) w[i][k] += J.axis[k] * v[i];
    }
    {
      T pxw[3]; const double* pc = J.p;
      cross(pc, paw, pxw);
      for (int k = 0; k < 3; ++k) t[k] = pal[k] - pxw[k];
      rot_t(R, t, al[i]);
      rot_t(R, paw, aw[i]);
      for (int k = 0; k < 3; ++k) aw[i][k] += J.axis[k] * a[i];
      {   // + v_i x (S qd): (v x s, w x s), s = axis qd
        T s[3] = {J.axis[0] * v[i], J.axis[1] * v[i], J.axis[2] * v[i]}, r1[3], r2[3];
        cross(vl[i], s, r1); cross(w[i], s, r2);
        for (int k = 0; k < 3; ++k) { al[i][k] += r1[k]; aw[i][k] += r2[k]; }
      }
    }
    // f = I a + v x* (I v); I (vl, w) = (m (vl - c x w), I_c w + c x f)
    const double* c = J.c;
    {
      T cxw[3]; cross(c, aw[i], cxw);
      for (int k = 0; k < 3; ++k) f[i][k] = J.mass * (al[i][k] - cxw[k]);
      T Iw[3]; for (int r = 0; r < 3; ++r) Iw[r] = J.I[3 * r] * aw[i][0] + J.I[3 * r + 1] * aw[i][1] + J.I[3 * r + 2] * aw[i][2];
      T cxf[3]; cross(c, f[i], cxf);
      for (int k = 0; k < 3; ++k) m[i][k] = Iw[k] + cxf[k];
    }
    {   // + v x* (I v)
      T hf[3], hm[3], cxw[3];
      cross(c, w[i], cxw);
      for (int k = 0; k < 3; ++k) hf[k] = J.mass * (vl[i][k] - cxw[k]);
      T Iw[3]; for (int r = 0; r < 3; ++r) Iw[r] = J.I[3 * r] * w[i][0] + J.I[3 * r + 1] * w[i][1] + J.I[3 * r + 2] * w[i][2];
      T cxf[3]; cross(c, hf, cxf);
      for (int k = 0; k < 3; ++k) hm[k] = Iw[k] + cxf[k];
      // (vl, w) x* (hf, hm) = (w x hf, w x hm + vl x hf)
      T r1[3], r2[3], r3[3];
      cross(w[i], hf, r1); cross(w[i], hm, r2); cross(vl[i], hf, r3);
      for (int k = 0; k < 3; ++k) { f[i][k] += r1[k]; m[i][k] += r2[k] + r3[k]; }
      for (int k = 0; k < 3; ++k) { pv[k] = vl[i][k]; pw[k] = w[i][k]; }
    }
    for (int k = 0; k < 3; ++k) { pal[k] = al[i][k]; paw[k] = aw[i][k]; }
  }
  for (int i = n - 1; i >= 0; --i) {
    const Joint& J = ch.j[i];
    tau[i] = J.axis[0] * m[i][0] + J.axis[1] * m[i][1] + J.axis[2] * m[i][2] + J.armature * a[i];
    if (i > 0) {   // the parent's force += liMi . f: f' = R f, n' = R n + p x f'
      const auto R = rotation_of(P, i);
      T fr[3], nr[3], pxf[3]; const double* pc = J.p;
      rot(R, f[i], fr); rot(R, m[i], nr); cross(pc, fr, pxf);
      for (int k = 0; k < 3; ++k) { f[i - 1][k] += fr[k]; m[i - 1][k] += nr[k] + pxf[k]; }
    }
  }
}

// ------------------------------------------------------------------ small dense linear algebra
// Cholesky of the n x n SPD matrix A (row-major, in place: the lower factor); false if not positive
template <int NN = 0>
bool cholesky(double* A, int n_, int lda) {
  const int n = NN ? NN : n_;
  for (int j = 0; j < n; ++j) {
    double d = A[j * lda + j];
    for (int k = 0; k < j; ++k) d -= A[j * lda + k] * A[j * lda + k];
    if (!(d > 0.0)) return false;
    d = std::sqrt(d);
    A[j * lda + j] = d;
    for (int i = j + 1; i < n; ++i) {
      double s = A[i * lda + j];
      for (int k = 0; k < j; ++k) s -= A[i * lda + k] * A[j * lda + k];
      A[i * lda + j] = s / d;
    }
  }
  return true;
}

// solve L L^T X = B for m columns of B (n x m, row-major, ldb), in place
template <int NN = 0, int MM = 0>
void chol_solve(const double* L, int n_, int lda, double* B, int m_, int ldb) {
  const int n = NN ? NN : n_, m = MM ? MM : m_;
  for (int c = 0; c < m; ++c) {
    for (int i = 0; i < n; ++i) {
      double s = B[i * ldb + c];
      for (int k = 0; k < i; ++k) s -= L[i * lda + k] * B[k * ldb + c];
      B[i * ldb + c] = s / L[i * lda + i];
    }
    for (int i = n - 1; i >= 0; --i) {
      double s = B[i * ldb + c];
      for (int k = i + 1; k < n; ++k) s -= L[k * lda + i] * B[k * ldb + c];
      B[i * ldb + c] = s / L[i * lda + i];
    }
  }
}

// ------------------------------------------------------------------ the dynamics
struct Dyn {
  const Chain* ch;
  // M (with armature) and its Cholesky factor at the last pose
  double M[MAXJ * MAXJ], L[MAXJ * MAXJ];
  Pose<double> P;
};

// joint-space inertia at the pose in d->P by the composite rigid bodies (CRBA), factorised; false if not SPD.
// A composite inertia about a joint's origin, in its frame: mass m, first moment h = m c, rotational
// inertia I about the origin (force of a motion (v, w): f = m v - h x w, n = I w + h x v).
template <int NJ>
bool mass_matrix(Dyn* d) {
  const Chain& ch = *d->ch;
  const int n = joints<NJ>(ch);
  double m[MAXJ], h[MAXJ][3], I[MAXJ][9];
  for (int i = n - 1; i >= 0; --i) {
    const Joint& J = ch.j[i];
    const double* c = J.c;
    const double cc = c[0] * c[0] + c[1] * c[1] + c[2] * c[2];
    m[i] = J.mass;
    for (int k = 0; k < 3; ++k) h[i][k] = J.mass * c[k];
    for (int r = 0; r < 3; ++r)          // I_c - m [c]x^2 = I_c + m (|c|^2 1 - c c^T)
      for (int k = 0; k < 3; ++k) I[i][3 * r + k] = J.I[3 * r + k] + J.mass * ((r == k ? cc : 0.0) - c[r] * c[k]);
    if (i + 1 == n) continue;
    // + the composite of i+1 .. n-1 seen from joint i: liMi = (R, p) of joint i+1
    const double* R = d->P.R[i + 1];
    const double* p = ch.j[i + 1].p;
    const double mc = m[i + 1];
    double hr[3], RI[9];
    rot(R, h[i + 1], hr);
    for (int r = 0; r < 3; ++r)
      for (int k = 0; k < 3; ++k)
        RI[3 * r + k] = R[3 * r] * I[i + 1][k] + R[3 * r + 1] * I[i + 1][3 + k] + R[3 * r + 2] * I[i + 1][6 + k];
    const double hp = hr[0] * p[0] + hr[1] * p[1] + hr[2] * p[2], pp = p[0] * p[0] + p[1] * p[1] + p[2] * p[2];
    for (int r = 0; r < 3; ++r)          // R I R^T - (p hr^T + hr p^T - 2 (hr.p) 1) + m (|p|^2 1 - p p^T)
      for (int k = 0; k < 3; ++k) {
        double rir = RI[3 * r] * R[3 * k] + RI[3 * r + 1] * R[3 * k + 1] + RI[3 * r + 2] * R[3 * k + 2];
        double diag = r == k ? 2.0 * hp + mc * pp : 0.0;
        I[i][3 * r + k] += rir - p[r] * hr[k] - hr[r] * p[k] + diag - mc * p[r] * p[k];
      }
    m[i] += mc;
    for (int k = 0; k < 3; ++k) h[i][k] += hr[k] + mc * p[k];
  }
  for (int i = 0; i < n; ++i) {
    // the force of composite i under its joint's unit motion (0, a), carried down the chain
    const double* a = ch.j[i].axis;
    double f[3], nv[3];
    cross(a, h[i], f);                   // f = -h x a = a x h
    for (int r = 0; r < 3; ++r) nv[r] = I[i][3 * r] * a[0] + I[i][3 * r + 1] * a[1] + I[i][3 * r + 2] * a[2];
    d->M[i * MAXJ + i] = a[0] * nv[0] + a[1] * nv[1] + a[2] * nv[2] + ch.j[i].armature;
    for (int j = i - 1; j >= 0; --j) {   // to joint j's frame: f' = R f, n' = R n + p x f'
      const double* R = d->P.R[j + 1];
      double fr[3], nr[3], pxf[3];
      rot(R, f, fr); rot(R, nv, nr); cross(ch.j[j + 1].p, fr, pxf);
      for (int k = 0; k < 3; ++k) { f[k] = fr[k]; nv[k] = nr[k] + pxf[k]; }
      const double* aj = ch.j[j].axis;
      d->M[i * MAXJ + j] = d->M[j * MAXJ + i] = aj[0] * nv[0] + aj[1] * nv[1] + aj[2] * nv[2];
    }
  }
  std::memcpy(d->L, d->M, sizeof(d->M));
  return cholesky<NJ>(d->L, n, MAXJ);
}

// a = M(q)^-1 (tau - b(q, v)); false if M is not SPD
template <int NJ>
bool acceleration(Dyn* d, const double* q, const double* v, const double* tau, double* a) {
  const Chain& ch = *d->ch;
  const int n = joints<NJ>(ch);
  pose_of<NJ>(ch, q, &d->P);
  if (!mass_matrix<NJ>(d)) return false;
  double zero[MAXJ] = {0.0}, b[MAXJ];
  rnea<NJ, double>(ch, d->P, v, zero, b);
  for (int i = 0; i < n; ++i) a[i] = tau[i] - b[i];
  chol_solve<NJ, 1>(d->L, n, MAXJ, a, 1, 1);
  return true;
}

// a and its derivatives: a_x (n x 2n, row-major), a_tau = M^-1 (n x n)
template <int NJ, int N>
bool acceleration_derivatives(Dyn* d, const double* q, const double* v, const double* tau, double* a,
                              double* a_x, double* a_tau) {
  const Chain& ch = *d->ch;
  const int n = joints<NJ>(ch);
  if (!acceleration<NJ>(d, q, v, tau, a)) return false;
  Dual<N> vd[MAXJ], ad[MAXJ], td[MAXJ];
  for (int i = 0; i < n; ++i) {
    vd[i] = Dual<N>(v[i]); vd[i].d[n + i] = 1.0;
    ad[i] = Dual<N>(a[i]);
  }
  PoseDq P;
  pose_dq_of<NJ>(ch, q, &P);
  rnea<NJ, Dual<N>>(ch, P, vd, ad, td);
  // a_x = -M^-1 dtau/dx
  for (int i = 0; i < n; ++i)
    for (int k = 0; k < 2 * n; ++k) a_x[i * 2 * n + k] = -td[i].d[k];
  chol_solve<NJ, 2 * NJ>(d->L, n, MAXJ, a_x, 2 * n, 2 * n);
  for (int i = 0; i < n; ++i)
    for (int k = 0; k < n; ++k) a_tau[i * n + k] = (i == k) ? 1.0 : 0.0;
  chol_solve<NJ, NJ>(d->L, n, MAXJ, a_tau, n, n);
  return true;
}

template <int NJ>
bool accel_derivs(Dyn* d, const double* q, const double* v, const double* tau, double* a, double* a_x, double* a_tau) {
  if (NJ == 4) return acceleration_derivatives<NJ, 8>(d, q, v, tau, a, a_x, a_tau);
  if (d->ch->n <= 4) return acceleration_derivatives<0, 8>(d, q, v, tau, a, a_x, a_tau);
  return acceleration_derivatives<0, ND>(d, q, v, tau, a, a_x, a_tau);
}

// ------------------------------------------------------------------ the box QP (n <= 8 variables)
// min 1/2 w^T P w + q^T w, lo <= w <= hi, P SPD (n x n row-major): the exact minimiser by enumerating the
// active sets (3^n; fewest clamped first, so a variable at a bound with zero gradient counts as free).
// clamped[i] = 1 at a bound the gradient pushes against. Returns false if no set satisfied the KKT
// conditions (then w is the per-variable clip of the unconstrained minimiser).
bool box_qp(const double* P, const double* q, const double* lo, const double* hi, int n, double* w, int* clamped) {
  int total = 1;
  for (int i = 0; i < n; ++i) total *= 3;
  double tol[MAXJ];
  for (int i = 0; i < n; ++i) tol[i] = 1e-7 * (1.0 + hi[i] - lo[i]);
  for (int nclamped = 0; nclamped <= n; ++nclamped) {
    for (int code = 0; code < total; ++code) {
      int state[MAXJ], c = code, count = 0;
      for (int i = 0; i < n; ++i) { state[i] = c % 3; c /= 3; count += state[i] != 0; }
      if (count != nclamped) continue;
      double x[MAXJ];
      int free_idx[MAXJ], nf = 0;
      for (int i = 0; i < n; ++i) {
        if (state[i] == 1) x[i] = lo[i];
        else if (state[i] == 2) x[i] = hi[i];
        else free_idx[nf++] = i;
      }
      if (nf > 0) {
        double A[MAXJ * MAXJ], b[MAXJ];
        for (int r = 0; r < nf; ++r) {
          int i = free_idx[r];
          double s = q[i];
          for (int k = 0; k < n; ++k) if (state[k] != 0) s += P[i * n + k] * x[k];
          b[r] = -s;
          for (int k = 0; k < nf; ++k) A[r * MAXJ + k] = P[i * n + free_idx[k]];
        }
        if (!cholesky(A, nf, MAXJ)) continue;
        chol_solve(A, nf, MAXJ, b, 1, 1);
        bool ok = true;
        for (int r = 0; r < nf; ++r) {
          int i = free_idx[r];
          if (b[r] < lo[i] - tol[i] || b[r] > hi[i] + tol[i]) { ok = false; break; }
          x[free_idx[r]] = b[r];
        }
        if (!ok) continue;
      }
      bool kkt = true;
      for (int i = 0; i < n && kkt; ++i) {
        if (state[i] == 0) continue;
        double g = q[i];
        for (int k = 0; k < n; ++k) g += P[i * n + k] * x[k];
        double scale = 1e-9 * (1.0 + std::fabs(q[i]));
        if (state[i] == 1 && g < -scale) kkt = false;      // at lo the gradient must push down
        if (state[i] == 2 && g > scale) kkt = false;
      }
      if (!kkt) continue;
      for (int i = 0; i < n; ++i) {
        w[i] = x[i] < lo[i] ? lo[i] : (x[i] > hi[i] ? hi[i] : x[i]);
        clamped[i] = state[i] != 0;
      }
      return true;
    }
  }
  return false;
}

template <int NJ>
int aba_impl(const double* chain, int nj, int m, const double* q, const double* v, const double* tau,
           double* a, double* a_x, double* a_tau) {
  Chain ch;
  if (!parse_chain(chain, nj, &ch)) return -1;
  Dyn d; d.ch = &ch;
  const int n = nj;
  for (int p = 0; p < m; ++p) {
    bool ok = a_x ? accel_derivs<NJ>(&d, q + p * n, v + p * n, tau + p * n, a + p * n, a_x + p * n * 2 * n, a_tau + p * n * n)
                  : acceleration<NJ>(&d, q + p * n, v + p * n, tau + p * n, a + p * n);
    if (!ok) return -2;
  }
  return 0;
}

// The forward pass. offset (N x nu), gain (N x nu x nx) or null: u_k = offset_k + gain_k x_k.
// control_map (n x nu) or null (identity): tau = control_map u. With limit (nu) non-null: the motor torques
// zeta = motor_map u (null: u itself); a control with |zeta_j| > limit_j is replaced by its projection
// onto the box in the metric Q_ww = T^T Huu_k T (T = motor_inv; H (N x hz x hz) non-null, Huu its leading
// nu x nu block) or clipped in motor space (H null). Writes xs ((N+1) x nx), us (N x nu).
template <int NJ>
int rollout_impl(const double* chain, int nj, int N, const double* x0, const double* offset, const double* gain,
               const double* control_map, const double* limit, const double* motor_map, const double* motor_inv,
               const double* H, int hz, double h, double* xs, double* us) {
  Chain ch;
  if (!parse_chain(chain, nj, &ch)) return -1;
  Dyn d; d.ch = &ch;
  const int nq = NJ ? NJ : nj, nx = 2 * nq, nu = nq;
  const double h2 = 0.5 * h, h6 = h / 6.0;
  std::memcpy(xs, x0, nx * sizeof(double));
  for (int k = 0; k < N; ++k) {
    const double* x = xs + k * nx;
    double u[MAXJ], tau[MAXJ];
    for (int i = 0; i < nu; ++i) {
      double s = offset[k * nu + i];
      if (gain) {
        double g = 0.0;
        const double* K = gain + (k * nu + i) * nx;
        for (int j = 0; j < nx; ++j) g += K[j] * x[j];
        s += g;
      }
      u[i] = s;
    }
    if (limit) {
      double z[MAXJ];
      bool out = false;
      for (int i = 0; i < nu; ++i) {
        double s = u[i];
        if (motor_map) { s = 0.0; for (int j = 0; j < nu; ++j) s += motor_map[i * nu + j] * u[j]; }
        z[i] = s;
        if (std::fabs(s) > limit[i]) out = true;
      }
      if (out) {
        double w[MAXJ];
        if (H) {
          // Q_ww = T^T Huu T, q = -Q_ww z
          double HT[MAXJ * MAXJ], Q[MAXJ * MAXJ], qv[MAXJ], lo[MAXJ];
          const double* Hk = H + static_cast<long>(k) * hz * hz;
          for (int r = 0; r < nu; ++r)
            for (int c = 0; c < nu; ++c) {
              double s = 0.0;
              for (int j = 0; j < nu; ++j) s += Hk[r * hz + j] * (motor_inv ? motor_inv[j * nu + c] : (j == c));
              HT[r * MAXJ + c] = s;
            }
          for (int r = 0; r < nu; ++r)
            for (int c = 0; c < nu; ++c) {
              double s = 0.0;
              for (int j = 0; j < nu; ++j) s += (motor_inv ? motor_inv[j * nu + r] : (j == r)) * HT[j * MAXJ + c];
              Q[r * nu + c] = s;
            }
          for (int r = 0; r < nu; ++r) {
            double s = 0.0;
            for (int c = 0; c < nu; ++c) s += Q[r * nu + c] * z[c];
            qv[r] = -s; lo[r] = -limit[r];
          }
          int clamped[MAXJ];
          if (!box_qp(Q, qv, lo, limit, nu, w, clamped))
            for (int i = 0; i < nu; ++i) w[i] = z[i] < -limit[i] ? -limit[i] : (z[i] > limit[i] ? limit[i] : z[i]);
        } else {
          for (int i = 0; i < nu; ++i) w[i] = z[i] < -limit[i] ? -limit[i] : (z[i] > limit[i] ? limit[i] : z[i]);
        }
        for (int i = 0; i < nu; ++i) {
          if (!motor_inv) { u[i] = w[i]; continue; }
          double s = 0.0;
          for (int j = 0; j < nu; ++j) s += motor_inv[i * nu + j] * w[j];
          u[i] = s;
        }
      }
    }
    std::memcpy(us + k * nu, u, nu * sizeof(double));
    for (int i = 0; i < nq; ++i) {
      if (!control_map) { tau[i] = u[i]; continue; }
      double s = 0.0;
      for (int j = 0; j < nu; ++j) s += control_map[i * nu + j] * u[j];
      tau[i] = s;
    }
    const double* q = x;
    const double* v = x + nq;
    double a1[MAXJ], a2[MAXJ], a3[MAXJ], a4[MAXJ], qs[MAXJ], v2[MAXJ], v3[MAXJ], v4[MAXJ];
    bool ok = acceleration<NJ>(&d, q, v, tau, a1);
    for (int i = 0; i < nq; ++i) { v2[i] = v[i] + h2 * a1[i]; qs[i] = q[i] + h2 * v[i]; }
    ok = ok && acceleration<NJ>(&d, qs, v2, tau, a2);
    for (int i = 0; i < nq; ++i) { v3[i] = v[i] + h2 * a2[i]; qs[i] = q[i] + h2 * v2[i]; }
    ok = ok && acceleration<NJ>(&d, qs, v3, tau, a3);
    for (int i = 0; i < nq; ++i) { v4[i] = v[i] + h * a3[i]; qs[i] = q[i] + h * v3[i]; }
    ok = ok && acceleration<NJ>(&d, qs, v4, tau, a4);
    if (!ok) {   // diverged (a state no longer finite): the rest is NaN, as the Python loop's would be
      for (long r = (k + 1) * nx; r < static_cast<long>(N + 1) * nx; ++r) xs[r] = NAN;
      for (long r = (k + 1) * nu; r < static_cast<long>(N) * nu; ++r) us[r] = NAN;
      return 1;
    }
    double* xn = xs + (k + 1) * nx;
    for (int i = 0; i < nq; ++i) {
      xn[i] = q[i] + h6 * (v[i] + v4[i] + 2.0 * (v2[i] + v3[i]));
      xn[nq + i] = v[i] + h6 * (a1[i] + a4[i] + 2.0 * (a2[i] + a3[i]));
    }
  }
  return 0;
}

// [A_k B_k] = dF/d[x, u] (N x nx x (nx + nu)) of the RK4 step at each knot (xs N x nx, us N x nu)
template <int NJ>
int derivatives_impl(const double* chain, int nj, int N, const double* xs, const double* us,
                   const double* control_map, double h, double* AB) {
  Chain ch;
  if (!parse_chain(chain, nj, &ch)) return -1;
  Dyn d; d.ch = &ch;
  const int nq = NJ ? NJ : nj, nx = 2 * nq, nu = nq, nz = nx + nu;
  double E[2 * MAXJ * 3 * MAXJ], dx_s[2 * MAXJ * 3 * MAXJ], dk[2 * MAXJ * 3 * MAXJ], total[2 * MAXJ * 3 * MAXJ];
  for (int k = 0; k < N; ++k) {
    const double* x = xs + k * nx;
    const double* u = us + k * nu;
    double tau[MAXJ];
    for (int i = 0; i < nq; ++i) {
      if (!control_map) { tau[i] = u[i]; continue; }
      double s = 0.0;
      for (int j = 0; j < nu; ++j) s += control_map[i * nu + j] * u[j];
      tau[i] = s;
    }
    std::memset(E, 0, sizeof(double) * nx * nz);
    for (int i = 0; i < nx; ++i) E[i * nz + i] = 1.0;
    std::memcpy(dx_s, E, sizeof(double) * nx * nz);
    std::memset(total, 0, sizeof(double) * nx * nz);
    double qs[MAXJ], vs[MAXJ];
    std::memcpy(qs, x, nq * sizeof(double));
    std::memcpy(vs, x + nq, nq * sizeof(double));
    static const double c_next[4] = {0.5, 0.5, 1.0, -1.0}, weight[4] = {1.0, 2.0, 2.0, 1.0};
    for (int stage = 0; stage < 4; ++stage) {
      double a[MAXJ], a_x[MAXJ * 2 * MAXJ], a_tau[MAXJ * MAXJ], a_u[MAXJ * MAXJ];
      if (!accel_derivs<NJ>(&d, qs, vs, tau, a, a_x, a_tau)) return -2;
      // a_u = a_tau control_map
      for (int i = 0; i < nq; ++i)
        for (int j = 0; j < nu; ++j) {
          if (!control_map) { a_u[i * nu + j] = a_tau[i * nq + j]; continue; }
          double s = 0.0;
          for (int l = 0; l < nq; ++l) s += a_tau[i * nq + l] * control_map[l * nu + j];
          a_u[i * nu + j] = s;
        }
      // dk[:nq] = dx_s[nq:]; dk[nq:] = a_x dx_s; dk[nq:, nx:] += a_u
      for (int i = 0; i < nq; ++i)
        for (int c = 0; c < nz; ++c) dk[i * nz + c] = dx_s[(nq + i) * nz + c];
      for (int i = 0; i < nq; ++i)
        for (int c = 0; c < nz; ++c) {
          double s = 0.0;
          for (int l = 0; l < nx; ++l) s += a_x[i * nx + l] * dx_s[l * nz + c];
          dk[(nq + i) * nz + c] = s;
        }
      for (int i = 0; i < nq; ++i)
        for (int j = 0; j < nu; ++j) dk[(nq + i) * nz + nx + j] += a_u[i * nu + j];
      for (int r = 0; r < nx * nz; ++r) total[r] += weight[stage] * dk[r];
      if (stage < 3) {
        double c = c_next[stage] * h;
        for (int i = 0; i < nq; ++i) { double qn = x[i] + c * vs[i]; vs[i] = x[nq + i] + c * a[i]; qs[i] = qn; }
        for (int r = 0; r < nx * nz; ++r) dx_s[r] = E[r] + c * dk[r];
      }
    }
    double* out = AB + static_cast<long>(k) * nx * nz;
    for (int r = 0; r < nx * nz; ++r) out[r] = E[r] + (h / 6.0) * total[r];
  }
  return 0;
}

// The Riccati backward pass on stacked stage models (ilqr.ILQR.backward's algebra):
// F (N x (nx+1) x hz), L (N x hz x hz), hz = nu + nx + 1, V (terminal, (nx+1) x (nx+1)). Regularisation
// reg * F_x^T F_x on the policy's rows. With limit: z_nom (N x nu) the nominal motor torques, motor_map
// (nu x nu, null: identity), motor_inv T; a knot whose step would leave the box gets the box policy.
// Writes G (N x nu x (nx+1)) and Hs (N x hz x hz). Returns 0, or 1 if a Q_uu was not positive definite.
template <int NX, int NU>
int backward_impl(int N, int nx_, int nu_, const double* F, const double* L, const double* Vn, double reg,
                const double* limit, const double* z_nom, const double* motor_map, const double* motor_inv,
                double* G, double* Hs) {
  const int nx = NX ? NX : nx_, nu = NU ? NU : nu_;
  const int hz = nu + nx + 1, nv = nx + 1;
  if (nu > MAXJ) return -1;
  double* V = new double[nv * nv];
  double* VF = new double[nv * hz];
  double* Hr = new double[nu * hz];
  double* HP = new double[hz * nv];
  double* P = new double[hz * nv];
  std::memcpy(V, Vn, sizeof(double) * nv * nv);
  int status = 0;
  for (int k = N - 1; k >= 0; --k) {
    const double* Fk = F + static_cast<long>(k) * nv * hz;
    double* H = Hs + static_cast<long>(k) * hz * hz;
    // VF = V F (nv x hz); H = F^T VF + L
    for (int r = 0; r < nv; ++r)
      for (int c = 0; c < hz; ++c) {
        double s = 0.0;
        for (int j = 0; j < nv; ++j) s += V[r * nv + j] * Fk[j * hz + c];
        VF[r * hz + c] = s;
      }
    const double* Lk = L + static_cast<long>(k) * hz * hz;
    for (int r = 0; r < hz; ++r)
      for (int c = 0; c < hz; ++c) {
        double s = 0.0;
        for (int j = 0; j < nv; ++j) s += Fk[j * hz + r] * VF[j * hz + c];
        H[r * hz + c] = s + Lk[r * hz + c];
      }
    // the policy rows, regularised: Hr = H[:nu] + reg F_x[:, :nu]^T F_x
    for (int r = 0; r < nu; ++r)
      for (int c = 0; c < hz; ++c) {
        double s = H[r * hz + c];
        if (reg > 0) {
          double t = 0.0;
          for (int j = 0; j < nx; ++j) t += Fk[j * hz + r] * Fk[j * hz + c];
          s += reg * t;
        }
        Hr[r * hz + c] = s;
      }
    double Luu[MAXJ * MAXJ];
    for (int r = 0; r < nu; ++r)
      for (int c = 0; c < nu; ++c) Luu[r * MAXJ + c] = Hr[r * hz + c];
    if (!cholesky<NU>(Luu, nu, MAXJ)) { status = 1; break; }
    // X = Huu^-1 Hr[:, nu:] (nu x nv); P[:nu] = -X
    double* Gk = G + static_cast<long>(k) * nu * nv;
    for (int r = 0; r < nu; ++r)
      for (int c = 0; c < nv; ++c) Gk[r * nv + c] = Hr[r * hz + nu + c];
    chol_solve<NU, NX ? NX + 1 : 0>(Luu, nu, MAXJ, Gk, nv, nv);
    bool boxed = false;
    if (limit) {
      for (int i = 0; i < nu && !boxed; ++i) {
        double step = Gk[i * nv + nx];
        if (motor_map) { step = 0.0; for (int j = 0; j < nu; ++j) step += motor_map[i * nu + j] * Gk[j * nv + nx]; }
        if (std::fabs(z_nom[k * nu + i] - step) > limit[i] * (1.0 + 1e-12)) boxed = true;
      }
    }
    if (!boxed) {
      for (int r = 0; r < nu * nv; ++r) Gk[r] = -Gk[r];
    } else {   // Tassa 2014 in motor space: du = T dw
      double Qww[MAXJ * MAXJ], Qwz[MAXJ * (4 * MAXJ + 1)], HT[MAXJ * MAXJ];
      const int nw = nu;
      for (int r = 0; r < nu; ++r)
        for (int c = 0; c < nw; ++c) {
          double s = 0.0;
          for (int j = 0; j < nu; ++j) s += Hr[r * hz + j] * (motor_inv ? motor_inv[j * nu + c] : (j == c));
          HT[r * MAXJ + c] = s;
        }
      for (int r = 0; r < nw; ++r) {
        for (int c = 0; c < nw; ++c) {
          double s = 0.0;
          for (int j = 0; j < nu; ++j) s += (motor_inv ? motor_inv[j * nu + r] : (j == r)) * HT[j * MAXJ + c];
          Qww[r * nw + c] = s;
        }
        for (int c = 0; c < nv; ++c) {
          double s = 0.0;
          for (int j = 0; j < nu; ++j) s += (motor_inv ? motor_inv[j * nu + r] : (j == r)) * Hr[j * hz + nu + c];
          Qwz[r * nv + c] = s;
        }
      }
      double qw[MAXJ], lo[MAXJ], hi[MAXJ], w[MAXJ];
      int clamped[MAXJ];
      for (int i = 0; i < nw; ++i) {
        qw[i] = Qwz[i * nv + nx];
        lo[i] = -limit[i] - z_nom[k * nu + i];
        hi[i] = limit[i] - z_nom[k * nu + i];
      }
      if (!box_qp(Qww, qw, lo, hi, nw, w, clamped)) { status = 1; break; }
      double Gw[MAXJ * (4 * MAXJ + 1)];
      std::memset(Gw, 0, sizeof(double) * nw * nv);
      for (int i = 0; i < nw; ++i) Gw[i * nv + nx] = w[i];
      int fi[MAXJ], nf = 0;
      for (int i = 0; i < nw; ++i) if (!clamped[i]) fi[nf++] = i;
      if (nf > 0) {
        double A[MAXJ * MAXJ], B[MAXJ * (4 * MAXJ + 1)];
        for (int r = 0; r < nf; ++r) {
          for (int c = 0; c < nf; ++c) A[r * MAXJ + c] = Qww[fi[r] * nw + fi[c]];
          for (int c = 0; c < nx; ++c) B[r * nx + c] = -Qwz[fi[r] * nv + c];
        }
        if (!cholesky(A, nf, MAXJ)) { status = 1; break; }
        chol_solve(A, nf, MAXJ, B, nx, nx);
        for (int r = 0; r < nf; ++r)
          for (int c = 0; c < nx; ++c) Gw[fi[r] * nv + c] = B[r * nx + c];
      }
      for (int r = 0; r < nu; ++r)
        for (int c = 0; c < nv; ++c) {
          double s = 0.0;
          for (int j = 0; j < nw; ++j) s += (motor_inv ? motor_inv[r * nu + j] : (r == j)) * Gw[j * nv + c];
          Gk[r * nv + c] = s;
        }
    }
    // V = P^T H P, P = [G; I]
    for (int r = 0; r < nu; ++r)
      for (int c = 0; c < nv; ++c) P[r * nv + c] = Gk[r * nv + c];
    for (int r = 0; r < nv; ++r)
      for (int c = 0; c < nv; ++c) P[(nu + r) * nv + c] = (r == c) ? 1.0 : 0.0;
    for (int r = 0; r < hz; ++r)
      for (int c = 0; c < nv; ++c) {
        double s = 0.0;
        for (int j = 0; j < hz; ++j) s += H[r * hz + j] * P[j * nv + c];
        HP[r * nv + c] = s;
      }
    for (int r = 0; r < nv; ++r)
      for (int c = 0; c < nv; ++c) {
        double s = 0.0;
        for (int j = 0; j < hz; ++j) s += P[j * nv + r] * HP[j * nv + c];
        V[r * nv + c] = s;
      }
  }
  delete[] V; delete[] VF; delete[] Hr; delete[] HP; delete[] P;
  return status;
}

// The goal planner's running and terminal cost (cost.MotorLossCost, the reference): J and, with L non-null,
// the stage matrices L (N x hz x hz over [du, dx, 1], hz = 3 nj + 1): the quadratic's diagonal, the joint
// range's one-sided penalty (lower null: none), the braking loss's Gauss-Newton Hessian and the gradients.
int loss_cost(int nj, int N, const double* xs, const double* us, const double* x_goal, const double* Q,
              const double* R, const double* Qf, double dt, const double* lower, const double* upper,
              double limit_weight, const double* S, double loss_weight, double eps, double* J, double* L) {
  const int nq = nj, nx = 2 * nj, nu = nj, hz = nu + nx + 1;
  if (nj < 1 || nj > MAXJ) return -1;
  const double eps2 = eps * eps;
  double quad = 0.0, control = 0.0, limits = 0.0, loss = 0.0;
  for (int k = 0; k < N; ++k) {
    const double* x = xs + static_cast<long>(k) * nx;
    const double* u = us + static_cast<long>(k) * nu;
    double e[2 * MAXJ], excess[MAXJ], mu_dot[MAXJ], p[MAXJ], d1[MAXJ], d2[MAXJ];
    for (int i = 0; i < nx; ++i) { e[i] = x[i] - x_goal[i]; quad += e[i] * Q[i] * e[i]; }
    for (int i = 0; i < nu; ++i) control += u[i] * R[i] * u[i];
    for (int i = 0; i < nq; ++i) {
      double q = x[i];
      excess[i] = lower ? q - (q < lower[i] ? lower[i] : (q > upper[i] ? upper[i] : q)) : 0.0;
      limits += excess[i] * excess[i];
    }
    for (int j = 0; j < nu; ++j) {
      double m = 0.0;
      for (int i = 0; i < nq; ++i) m += S[j * nq + i] * x[nq + i];
      mu_dot[j] = m;
      p[j] = u[j] * m;
      double root = std::sqrt(p[j] * p[j] + eps2);
      loss += 0.5 * (root - p[j]);
      d1[j] = dt * loss_weight * 0.5 * (p[j] / root - 1.0);
      d2[j] = dt * loss_weight * 0.5 * eps2 / (root * root * root);
    }
    if (!L) continue;
    double* Lk = L + static_cast<long>(k) * hz * hz;
    std::memset(Lk, 0, sizeof(double) * hz * hz);
    double g[3 * MAXJ];                       // [l_u, l_x]
    for (int j = 0; j < nu; ++j) { Lk[j * hz + j] = dt * R[j]; g[j] = dt * u[j] * R[j] + d1[j] * mu_dot[j]; }
    for (int i = 0; i < nx; ++i) {
      double curvature = dt * Q[i], grad = dt * e[i] * Q[i];
      if (i < nq && limit_weight > 0.0) {
        grad += dt * limit_weight * excess[i];
        if (excess[i] != 0.0) curvature += dt * limit_weight;
      }
      if (i >= nq)
        for (int j = 0; j < nu; ++j) grad += d1[j] * u[j] * S[j * nq + (i - nq)];
      Lk[(nu + i) * hz + nu + i] = curvature;
      g[nu + i] = grad;
    }
    // d2_j grad p_j grad p_j^T: grad p_j = mu_dot_j at u_j, u_j S[j, i] at v_i
    for (int j = 0; j < nu; ++j) {
      if (d2[j] == 0.0) continue;
      double gp[3 * MAXJ] = {0.0};
      gp[j] = mu_dot[j];
      for (int i = 0; i < nq; ++i) gp[nu + nq + i] = u[j] * S[j * nq + i];
      for (int a = 0; a < nu + nx; ++a) {
        if (gp[a] == 0.0) continue;
        for (int b = 0; b < nu + nx; ++b) Lk[a * hz + b] += d2[j] * (gp[a] * gp[b]);   // symmetric to the bit
      }
    }
    for (int a = 0; a < nu + nx; ++a) { Lk[a * hz + hz - 1] = g[a]; Lk[(hz - 1) * hz + a] = g[a]; }
  }
  const double* xn = xs + static_cast<long>(N) * nx;
  double terminal = 0.0;
  for (int i = 0; i < nx; ++i) { double e = xn[i] - x_goal[i]; terminal += e * (Qf[i] * e); }
  double running = 0.5 * dt * (quad + control);
  if (lower && limit_weight > 0.0) running += 0.5 * dt * limit_weight * limits;
  *J = running + 0.5 * terminal + dt * loss_weight * loss;
  return 0;
}

}  // namespace

extern "C" {

// sizes the Python side checks against
int bk_abi(void) { return 1; }

// a (m x n) and, with a_x / a_tau non-null, the derivatives (m x n x 2n, m x n x n) at m points
int bk_aba(const double* chain, int nj, int m, const double* q, const double* v, const double* tau,
           double* a, double* a_x, double* a_tau) {
  return nj == 4 ? aba_impl<4>(chain, nj, m, q, v, tau, a, a_x, a_tau) : aba_impl<0>(chain, nj, m, q, v, tau, a, a_x, a_tau);
}

int bk_rollout(const double* chain, int nj, int N, const double* x0, const double* offset, const double* gain,
               const double* control_map, const double* limit, const double* motor_map, const double* motor_inv,
               const double* H, int hz, double h, double* xs, double* us) {
  return (nj == 4 ? rollout_impl<4> : rollout_impl<0>)(chain, nj, N, x0, offset, gain, control_map, limit, motor_map,
                                                        motor_inv, H, hz, h, xs, us);
}

int bk_derivatives(const double* chain, int nj, int N, const double* xs, const double* us,
                   const double* control_map, double h, double* AB) {
  return (nj == 4 ? derivatives_impl<4> : derivatives_impl<0>)(chain, nj, N, xs, us, control_map, h, AB);
}

int bk_backward(int N, int nx, int nu, const double* F, const double* L, const double* Vn, double reg,
                const double* limit, const double* z_nom, const double* motor_map, const double* motor_inv,
                double* G, double* Hs) {
  return (nx == 8 && nu == 4 ? backward_impl<8, 4> : backward_impl<0, 0>)(N, nx, nu, F, L, Vn, reg, limit, z_nom,
                                                                          motor_map, motor_inv, G, Hs);
}

int bk_loss_cost(int nj, int N, const double* xs, const double* us, const double* x_goal, const double* Q,
                 const double* R, const double* Qf, double dt, const double* lower, const double* upper,
                 double limit_weight, const double* S, double loss_weight, double eps, double* J, double* L) {
  return loss_cost(nj, N, xs, us, x_goal, Q, R, Qf, dt, lower, upper, limit_weight, S, loss_weight, eps, J, L);
}

int bk_box_qp(const double* P, const double* q, const double* lo, const double* hi, int n, double* w, int* clamped) {
  if (n > MAXJ) return -1;
  return box_qp(P, q, lo, hi, n, w, clamped) ? 0 : 1;
}

}  // extern "C"

static struct PyModuleDef kernels_module = {PyModuleDef_HEAD_INIT, "_kernels",
                                            "Compiled iLQR kernels (C entry points, loaded through ctypes).",
                                            -1, nullptr};

PyMODINIT_FUNC PyInit__kernels(void) { return PyModule_Create(&kernels_module); }
