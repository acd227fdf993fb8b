/* beltarm plant equations: see model.h. Spatial algebra in Featherstone's (angular; linear) order,
 * each body's quantities in its joint frame. The numbers of the arm come from description.h. */
#include "model.h"

#include <math.h>
#include <stdio.h>
#include <string.h>

#include "description.h"

#define THETA 0
#define THETA_DOT N_JOINTS
#define MU (2 * N_JOINTS)
#define MU_DOT (3 * N_JOINTS)

/* RK4 is stable for |lambda h| < 2.78 on the imaginary and real axes; keep a margin. */
#define RK4_STABLE_LAMBDA_H 2.5
#define STOP_DAMPING_RATIO 0.5  /* the joint stops: a contact that loses most of its energy in one bounce ... */
#define STOP_STIFFNESS_SCALE 10.0  /* ... ten times as stiff as the belts at that joint */
#define MAX_SUBSTEPS 10000  /* per communication step: kd = 5 Nm s/rad on a 1e-4 kg m^2 rotor needs ~20 per ms */

typedef double Vec3[3];
typedef double Vec6[6];
typedef double Mat6[6][6];

/* ------------------------------------------------------------------ small linear algebra */

static void cross3(const double a[3], const double b[3], double out[3]) {
    double r0 = a[1] * b[2] - a[2] * b[1];
    double r1 = a[2] * b[0] - a[0] * b[2];
    double r2 = a[0] * b[1] - a[1] * b[0];
    out[0] = r0; out[1] = r1; out[2] = r2;
}

/* Rotation about the unit axis a by angle q (Rodrigues). */
static void axis_rotation(const double a[3], double q, double R[3][3]) {
    double c = cos(q), s = sin(q), t = 1.0 - c;
    R[0][0] = c + t * a[0] * a[0];        R[0][1] = t * a[0] * a[1] - s * a[2]; R[0][2] = t * a[0] * a[2] + s * a[1];
    R[1][0] = t * a[0] * a[1] + s * a[2]; R[1][1] = c + t * a[1] * a[1];        R[1][2] = t * a[1] * a[2] - s * a[0];
    R[2][0] = t * a[0] * a[2] - s * a[1]; R[2][1] = t * a[1] * a[2] + s * a[0]; R[2][2] = c + t * a[2] * a[2];
}

static void mat3_mul(const double A[3][3], const double B[3][3], double C[3][3]) {
    for (int i = 0; i < 3; i++)
        for (int j = 0; j < 3; j++)
            C[i][j] = A[i][0] * B[0][j] + A[i][1] * B[1][j] + A[i][2] * B[2][j];
}

/* Spatial transforms of a joint with x_parent = R x_child + p (Featherstone's X = [E 0; -E px E], E = R^T),
 * written out on 3x3 blocks. */

/* v_child = X v_parent: w_c = R^T w_p, v_c = R^T (v_p - p x w_p). */
static void motion_to_child(const double R[3][3], const double p[3], const Vec6 vp, Vec6 vc) {
    Vec3 pw, lin;
    cross3(p, vp, pw);
    for (int k = 0; k < 3; k++) lin[k] = vp[3 + k] - pw[k];
    for (int i = 0; i < 3; i++) {
        vc[i] = R[0][i] * vp[0] + R[1][i] * vp[1] + R[2][i] * vp[2];
        vc[3 + i] = R[0][i] * lin[0] + R[1][i] * lin[1] + R[2][i] * lin[2];
    }
}

/* f_parent += X^T f_child: f_p = R f_c, n_p = R n_c + p x f_p. */
static void add_force_to_parent(const double R[3][3], const double p[3], const Vec6 fc, Vec6 fp) {
    Vec3 n, f, pf;
    for (int i = 0; i < 3; i++) {
        n[i] = R[i][0] * fc[0] + R[i][1] * fc[1] + R[i][2] * fc[2];
        f[i] = R[i][0] * fc[3] + R[i][1] * fc[4] + R[i][2] * fc[5];
    }
    cross3(p, f, pf);
    for (int i = 0; i < 3; i++) {
        fp[i] += n[i] + pf[i];
        fp[3 + i] += f[i];
    }
}

/* out = R M R^T for the 3x3 block at (row, col) of I; symmetric blocks fill the lower triangle by copy. */
static void rotate_block(const double R[3][3], const Mat6 I, int row, int col, int symmetric, double out[3][3]) {
    double MR[3][3];  /* M R^T */
    for (int i = 0; i < 3; i++)
        for (int j = 0; j < 3; j++)
            MR[i][j] = I[row + i][col] * R[j][0] + I[row + i][col + 1] * R[j][1] + I[row + i][col + 2] * R[j][2];
    for (int i = 0; i < 3; i++)
        for (int j = symmetric ? i : 0; j < 3; j++)
            out[i][j] = R[i][0] * MR[0][j] + R[i][1] * MR[1][j] + R[i][2] * MR[2][j];
    if (symmetric) {
        out[1][0] = out[0][1];
        out[2][0] = out[0][2];
        out[2][1] = out[1][2];
    }
}

/* I_parent += X^T I X. With I = [A B; B^T C] rotated to A', B', C' (R . R^T):
 * [A' - B' px + px B'^T - px C' px, B' + px C'; (B' + px C')^T, C']. */
static void add_inertia_to_parent(const double R[3][3], const double p[3], const Mat6 I, Mat6 out) {
    double A[3][3], B[3][3], C[3][3], pC[3][3], BpT[3][3];
    rotate_block(R, I, 0, 0, 1, A);
    rotate_block(R, I, 0, 3, 0, B);
    rotate_block(R, I, 3, 3, 1, C);
    /* pC = px C (column j: p x C_j); BpT = B' px^T ... computed as px B'^T via rows of B'. */
    for (int j = 0; j < 3; j++) {
        Vec3 col = {C[0][j], C[1][j], C[2][j]}, pc;
        cross3(p, col, pc);
        for (int i = 0; i < 3; i++) pC[i][j] = pc[i];
    }
    for (int j = 0; j < 3; j++) {  /* (px B'^T)_{ij} = (p x B'_row_j)_i */
        Vec3 row = {B[j][0], B[j][1], B[j][2]}, pb;
        cross3(p, row, pb);
        for (int i = 0; i < 3; i++) BpT[i][j] = pb[i];
    }
    /* A'' = A' + BpT + BpT^T - pC px, with -B' px = (px B'^T)^T and (pC px)_{ij} = -(p x pC_row_i)_j */
    for (int i = 0; i < 3; i++) {
        Vec3 row = {pC[i][0], pC[i][1], pC[i][2]}, rp;
        cross3(row, p, rp);  /* (pC px)_row_i = row x ... : (M px)_{ij} = sum_k M_ik (px)_kj = (M_row_i x p)_j */
        for (int j = 0; j < 3; j++) {
            out[i][j] += A[i][j] + BpT[i][j] + BpT[j][i] - rp[j];
            out[i][j + 3] += B[i][j] + pC[i][j];
            out[i + 3][j] += B[j][i] + pC[j][i];
            out[i + 3][j + 3] += C[i][j];
        }
    }
}

static void mat6_vec(const Mat6 A, const Vec6 v, Vec6 out) {
    for (int i = 0; i < 6; i++) {
        double sum = 0.0;
        for (int j = 0; j < 6; j++) sum += A[i][j] * v[j];
        out[i] = sum;
    }
}

/* Motion cross product v x m u. */
static void cross_motion(const Vec6 v, const Vec6 u, Vec6 out) {
    Vec3 a, b;
    cross3(v, u, out);
    cross3(v, u + 3, a);
    cross3(v + 3, u, b);
    for (int i = 0; i < 3; i++) out[i + 3] = a[i] + b[i];
}

/* Force cross product v x f f. */
static void cross_force(const Vec6 v, const Vec6 f, Vec6 out) {
    Vec3 a, b;
    cross3(v, f, a);
    cross3(v + 3, f + 3, b);
    for (int i = 0; i < 3; i++) out[i] = a[i] + b[i];
    cross3(v, f + 3, out + 3);
}

/* Spatial inertia at the frame origin of mass m at c with rotational inertia Ic about c:
 * [Ic + m cx cx^T, m cx; m cx^T, m 1]. Adds to I. */
static void add_body_inertia(double m, const double c[3], const double Ic[3][3], Mat6 I) {
    const double cx[3][3] = {{0, -c[2], c[1]}, {c[2], 0, -c[0]}, {-c[1], c[0], 0}};
    double cc = c[0] * c[0] + c[1] * c[1] + c[2] * c[2];
    for (int i = 0; i < 3; i++)
        for (int j = 0; j < 3; j++) {
            I[i][j] += Ic[i][j] + m * ((i == j ? cc : 0.0) - c[i] * c[j]);
            I[i][j + 3] += m * cx[i][j];
            I[i + 3][j] += m * cx[j][i];
        }
    for (int i = 0; i < 3; i++) I[i + 3][i + 3] += m;
}

/* ------------------------------------------------------------------ the arm: articulated-body algorithm */

/* Joint i's transform from its parent body: x_parent = R x_child + p, R = R_placement rot(axis, q). */
static void joint_transform(int i, double q, double R[3][3], double p[3]) {
    double Rq[3][3];
    if (JOINT_ROTATION_IS_IDENTITY[i]) {
        axis_rotation(JOINT_AXIS[i], q, R);
    } else {
        axis_rotation(JOINT_AXIS[i], q, Rq);
        mat3_mul(JOINT_ROTATION[i], Rq, R);
    }
    for (int k = 0; k < 3; k++) p[k] = JOINT_TRANSLATION[i][k];
}

/* theta_ddot = FD(theta, theta_dot, tau) with gravity g (m/s^2 along -z); blocked joints are welded
 * (theta_ddot_i = 0, their reaction is taken by the brake). */
static void forward_dynamics(const Model *m, const double *theta, const double *theta_dot, const double *tau,
                             double g, const int *blocked, double *theta_ddot) {
    double R[N_JOINTS][3][3], p[N_JOINTS][3];
    Mat6 IA[N_JOINTS];
    Vec6 v[N_JOINTS], c[N_JOINTS], pA[N_JOINTS], U[N_JOINTS], a[N_JOINTS];
    double D[N_JOINTS], u[N_JOINTS];

    for (int i = 0; i < N_JOINTS; i++) {
        joint_transform(i, theta[i], R[i], p[i]);
        const double *s = JOINT_AXIS[i];
        Vec6 vJ = {s[0] * theta_dot[i], s[1] * theta_dot[i], s[2] * theta_dot[i], 0, 0, 0};
        int parent = JOINT_PARENT[i];
        if (parent < 0) {
            memcpy(v[i], vJ, sizeof(Vec6));
        } else {
            motion_to_child(R[i], p[i], v[parent], v[i]);
            for (int k = 0; k < 6; k++) v[i][k] += vJ[k];
        }
        cross_motion(v[i], vJ, c[i]);
        memcpy(IA[i], m->body_inertia[i], sizeof(Mat6));
        Vec6 Iv;
        mat6_vec(IA[i], v[i], Iv);
        cross_force(v[i], Iv, pA[i]);
    }
    for (int i = N_JOINTS - 1; i >= 0; i--) {
        const double *s = JOINT_AXIS[i];
        int parent = JOINT_PARENT[i];
        double (*Ia)[6] = IA[i];  /* becomes the inertia passed on to the parent, in place */
        Vec6 pa, Ic;
        if (!blocked[i]) {
            for (int k = 0; k < 6; k++) U[i][k] = Ia[k][0] * s[0] + Ia[k][1] * s[1] + Ia[k][2] * s[2];
            D[i] = U[i][0] * s[0] + U[i][1] * s[1] + U[i][2] * s[2];
            u[i] = tau[i] - (pA[i][0] * s[0] + pA[i][1] * s[1] + pA[i][2] * s[2]);
        } else {
            memset(U[i], 0, sizeof(Vec6));  /* welded: the whole articulated inertia passes on */
        }
        if (parent < 0) continue;
        double inv_D = blocked[i] ? 0.0 : 1.0 / D[i];
        if (!blocked[i]) {
            for (int r = 0; r < 6; r++) {
                double Ur = U[i][r] * inv_D;
                for (int k = 0; k < 6; k++) Ia[r][k] -= Ur * U[i][k];
            }
        }
        mat6_vec(Ia, c[i], Ic);
        double uD = blocked[i] ? 0.0 : u[i] * inv_D;
        for (int k = 0; k < 6; k++) pa[k] = pA[i][k] + Ic[k] + U[i][k] * uD;
        add_inertia_to_parent(R[i], p[i], Ia, IA[parent]);
        add_force_to_parent(R[i], p[i], pa, pA[parent]);
    }
    const Vec6 a_base = {0, 0, 0, 0, 0, g};  /* gravity as an upward base acceleration */
    for (int i = 0; i < N_JOINTS; i++) {
        int parent = JOINT_PARENT[i];
        motion_to_child(R[i], p[i], parent < 0 ? a_base : a[parent], a[i]);
        for (int k = 0; k < 6; k++) a[i][k] += c[i][k];
        if (blocked[i]) {
            theta_ddot[i] = 0.0;
            continue;
        }
        double Ua = 0.0;
        for (int k = 0; k < 6; k++) Ua += U[i][k] * a[i][k];
        theta_ddot[i] = (u[i] - Ua) / D[i];
        const double *s = JOINT_AXIS[i];
        for (int k = 0; k < 3; k++) a[i][k] += s[k] * theta_ddot[i];
    }
}

void model_mass_matrix_inverse(const Model *m, const double theta[N_JOINTS], double Minv[N_JOINTS][N_JOINTS]) {
    const double zero[N_JOINTS] = {0};
    const int free_joints[N_JOINTS] = {0};
    for (int j = 0; j < N_JOINTS; j++) {
        double tau[N_JOINTS] = {0}, col[N_JOINTS];
        tau[j] = 1.0;
        forward_dynamics(m, theta, zero, tau, 0.0, free_joints, col);
        for (int i = 0; i < N_JOINTS; i++) Minv[i][j] = col[i];
    }
}

/* ------------------------------------------------------------------ motors, belts and the state derivative */

static void actuation(const double *theta, double *mu) {  /* mu = S theta */
    for (int i = 0; i < N_JOINTS; i++) {
        double s = 0.0;
        for (int j = 0; j < N_JOINTS; j++) s += STRUCTURE_MATRIX[i][j] * theta[j];
        mu[i] = s;
    }
}

static void belt_torques(const Model *m, const double *x, double *beta) {
    double s_theta[N_JOINTS], s_theta_dot[N_JOINTS];
    actuation(x + THETA, s_theta);
    actuation(x + THETA_DOT, s_theta_dot);
    for (int i = 0; i < N_JOINTS; i++)
        beta[i] = m->p.belt_stiffness[i] * (x[MU + i] - s_theta[i])
                + m->belt_damping[i] * (x[MU_DOT + i] - s_theta_dot[i]);
}

static double saturate(double value, double limit) {
    return value > limit ? limit : (value < -limit ? -limit : value);
}

/* The motors' impedance law at state x, saturated (Nm). */
static double motor_law(const Model *m, const double *x, int i) {
    double zeta = m->motor_torque[i] + m->motor_stiffness[i] * (m->motor_position_setpoint[i] - x[MU + i])
                + m->motor_damping[i] * (m->motor_velocity_setpoint[i] - x[MU_DOT + i]);
    return saturate(zeta, m->p.motor_torque_limit[i]);
}

/* The mechanical stop of joint j at angle q, velocity w (Nm): a spring-damper that only pushes back. */
static double stop_torque(const Model *m, int j, double q, double w) {
    double t;
    if (q > m->p.joint_stop_upper[j]) {
        t = -m->stop_stiffness[j] * (q - m->p.joint_stop_upper[j]) - m->stop_damping[j] * w;
        return t < 0.0 ? t : 0.0;
    }
    if (q < m->p.joint_stop_lower[j]) {
        t = m->stop_stiffness[j] * (m->p.joint_stop_lower[j] - q) - m->stop_damping[j] * w;
        return t > 0.0 ? t : 0.0;
    }
    return 0.0;
}

/* xdot at x; zeta: the motors' torques there (Nm). */
static void derivatives(const Model *m, const double *x, double *xdot, double *zeta) {
    double beta[N_JOINTS], tau[N_JOINTS];
    belt_torques(m, x, beta);
    for (int j = 0; j < N_JOINTS; j++) {  /* tau = S^T beta - joint friction */
        double s = 0.0;
        for (int i = 0; i < N_JOINTS; i++) s += STRUCTURE_MATRIX[i][j] * beta[i];
        double w = x[THETA_DOT + j], coulomb = m->p.joint_coulomb_friction[j];
        tau[j] = s - m->p.joint_viscous_friction[j] * w - (coulomb > 0.0 ? coulomb * tanh(w / m->p.coulomb_velocity) : 0.0)
               + stop_torque(m, j, x[THETA + j], w);
    }
    forward_dynamics(m, x + THETA, x + THETA_DOT, tau, m->p.gravity, m->p.joint_blocked, xdot + THETA_DOT);
    for (int i = 0; i < N_JOINTS; i++) {
        xdot[THETA + i] = x[THETA_DOT + i];
        xdot[MU + i] = x[MU_DOT + i];
        zeta[i] = motor_law(m, x, i);
        if (m->p.motors_locked) {
            xdot[MU_DOT + i] = 0.0;
        } else {
            xdot[MU_DOT + i] = (zeta[i] - m->p.motor_viscous_friction[i] * x[MU_DOT + i] - beta[i])
                             / m->p.rotor_inertia[i];
        }
    }
}

/* The brakes hold: a locked motor or a blocked joint does not move. */
static void apply_brakes(Model *m) {
    for (int i = 0; i < N_JOINTS; i++) {
        if (m->p.motors_locked) m->x[MU_DOT + i] = 0.0;
        if (m->p.joint_blocked[i]) m->x[THETA_DOT + i] = 0.0;
    }
}

/* ------------------------------------------------------------------ parameters and initialisation */

#define FAIL(...) do { snprintf(message, size, __VA_ARGS__); return message; } while (0)

static const char *check_vector(const double *v, const char *name, double min, int strict, const char *unit,
                                char *message, size_t size) {
    for (int i = 0; i < N_JOINTS; i++) {
        if (!isfinite(v[i]) || (strict ? v[i] <= min : v[i] < min))
            FAIL("%s_%d = %g: expected a finite value %s %g %s", name, i + 1, v[i], strict ? ">" : ">=", min, unit);
    }
    return NULL;
}

static const char *check_scalar(double v, const char *name, double min, int strict, const char *unit,
                                char *message, size_t size) {
    if (!isfinite(v) || (strict ? v <= min : v < min))
        FAIL("%s = %g: expected a finite value %s %g %s", name, v, strict ? ">" : ">=", min, unit);
    return NULL;
}

const char *model_check_parameters(const Model *m, char *message, size_t size) {
    const Parameters *p = &m->p;
    const char *e;
    /* the motors' gains are inputs, checked before every step like the tunable parameters */
    if ((e = check_vector(m->motor_stiffness, "motor_stiffness", 0.0, 0, "Nm/rad", message, size))) return e;
    if ((e = check_vector(m->motor_damping, "motor_damping", 0.0, 0, "Nm s/rad", message, size))) return e;
    if ((e = check_scalar(p->payload_mass, "payload_mass", 0.0, 0, "kg", message, size))) return e;
    if ((e = check_vector(p->belt_stiffness, "belt_stiffness", 0.0, 1, "Nm/rad", message, size))) return e;
    if ((e = check_scalar(p->belt_damping_ratio, "belt_damping_ratio", 0.0, 0, "", message, size))) return e;
    if ((e = check_vector(p->rotor_inertia, "rotor_inertia", 0.0, 1, "kg m^2", message, size))) return e;
    if ((e = check_vector(p->motor_viscous_friction, "motor_viscous_friction", 0.0, 0, "Nm s/rad", message, size)))
        return e;
    if ((e = check_vector(p->motor_torque_limit, "motor_torque_limit", 0.0, 0, "Nm", message, size))) return e;
    if ((e = check_scalar(p->gravity, "gravity", 0.0, 0, "m/s^2", message, size))) return e;
    if ((e = check_vector(p->joint_viscous_friction, "joint_viscous_friction", 0.0, 0, "Nm s/rad", message, size)))
        return e;
    if ((e = check_vector(p->joint_coulomb_friction, "joint_coulomb_friction", 0.0, 0, "Nm", message, size)))
        return e;
    if ((e = check_scalar(p->coulomb_velocity, "coulomb_velocity", 0.0, 1, "rad/s", message, size))) return e;
    if ((e = check_vector(p->initial_joint_angle, "initial_joint_angle", -1e3, 0, "rad", message, size))) return e;
    if ((e = check_vector(p->initial_joint_velocity, "initial_joint_velocity", -1e4, 0, "rad/s", message, size)))
        return e;
    if ((e = check_scalar(p->internal_step, "internal_step", 0.0, 1, "s", message, size))) return e;
    for (int j = 0; j < N_JOINTS; j++)
        if (!(p->joint_stop_lower[j] < p->joint_stop_upper[j]))
            FAIL("joint_stop_lower_%d = %g, joint_stop_upper_%d = %g: expected lower < upper (rad)", j + 1,
                 p->joint_stop_lower[j], j + 1, p->joint_stop_upper[j]);
    return NULL;
}

/* The fastest root (1/s) of motor i on its belt, J s^2 + (D_mu + b + kd) s + (K_mu + kp) = 0, with the
 * other end held: the rotor's mode, which bounds the stable RK4 sub-step. */
static double motor_root(const Model *m, int i, double kp, double kd) {
    double J = m->p.rotor_inertia[i], K = m->p.belt_stiffness[i] + kp;
    double half = 0.5 * (m->belt_damping[i] + m->p.motor_viscous_friction[i] + kd) / J;
    return half * half > K / J ? half + sqrt(half * half - K / J) : sqrt(K / J);
}

const char *model_initialize(Model *m, char *message, size_t size) {
    const char *e = model_check_parameters(m, message, size);
    if (e) return e;

    memset(m->body_inertia, 0, sizeof(m->body_inertia));
    for (int i = 0; i < N_JOINTS; i++) add_body_inertia(BODY_MASS[i], BODY_COM[i], BODY_INERTIA[i], m->body_inertia[i]);
    const double no_rotational[3][3] = {{0}};
    add_body_inertia(m->p.payload_mass, PAYLOAD_POSITION, no_rotational, m->body_inertia[PAYLOAD_BODY]);

    /* D_mu,i = 2 ratio sqrt(K_mu,i m_i), m_i = 1 / (S M(theta_0)^-1 S^T)_ii: the arm inertia seen by belt i
     * with the motors held (the paper's modal situation), at the initial pose. */
    double Minv[N_JOINTS][N_JOINTS];
    model_mass_matrix_inverse(m, m->p.initial_joint_angle, Minv);
    for (int i = 0; i < N_JOINTS; i++) {
        double s = 0.0;
        for (int j = 0; j < N_JOINTS; j++)
            for (int k = 0; k < N_JOINTS; k++) s += STRUCTURE_MATRIX[i][j] * Minv[j][k] * STRUCTURE_MATRIX[i][k];
        m->belt_damping[i] = 2.0 * m->p.belt_damping_ratio * sqrt(m->p.belt_stiffness[i] / s);
    }

    /* The joint stops: STOP_STIFFNESS_SCALE times as stiff as the belts at the joint, damped at
     * STOP_DAMPING_RATIO with the arm's inertia at that joint, 1 / M(theta_0)^-1_jj. */
    for (int j = 0; j < N_JOINTS; j++) {
        double k = 0.0;
        for (int i = 0; i < N_JOINTS; i++) k += STRUCTURE_MATRIX[i][j] * m->p.belt_stiffness[i] * STRUCTURE_MATRIX[i][j];
        k *= STOP_STIFFNESS_SCALE;
        m->stop_stiffness[j] = k;
        m->stop_damping[j] = 2.0 * STOP_DAMPING_RATIO * sqrt(k / Minv[j][j]);
    }

    /* RK4 sub-step: at most internal_step, and short enough for the fastest eigenvalue, estimated as the
     * larger of the motor-side roots J s^2 + (D + b) s + K = 0 and sqrt(trace(M(theta_0)^-1 K_theta)); near a
     * stop, with K_theta + K_stop (every joint pressed into its stop: the stiffest the arm gets). */
    double rate = 0.0, trace = 0.0, stop_trace = 0.0;
    for (int i = 0; i < N_JOINTS; i++) rate = fmax(rate, motor_root(m, i, 0.0, 0.0));
    for (int j = 0; j < N_JOINTS; j++)
        for (int k = 0; k < N_JOINTS; k++) {
            double K_theta = 0.0;  /* (S^T K_mu S)_kj */
            for (int i = 0; i < N_JOINTS; i++)
                K_theta += STRUCTURE_MATRIX[i][k] * m->p.belt_stiffness[i] * STRUCTURE_MATRIX[i][j];
            trace += Minv[j][k] * K_theta;
            stop_trace += Minv[j][k] * (K_theta + (j == k ? m->stop_stiffness[j] : 0.0));
        }
    m->stop_substep = RK4_STABLE_LAMBDA_H / fmax(rate, sqrt(stop_trace));
    if (sqrt(trace) > rate) rate = sqrt(trace);
    m->substep = fmin(m->p.internal_step, RK4_STABLE_LAMBDA_H / rate);

    for (int i = 0; i < N_JOINTS; i++) {
        m->x[THETA + i] = m->p.initial_joint_angle[i];
        m->x[THETA_DOT + i] = m->p.initial_joint_velocity[i];
    }
    actuation(m->x + THETA, m->x + MU);
    actuation(m->x + THETA_DOT, m->x + MU_DOT);
    apply_brakes(m);
    model_update_outputs(m);
    return NULL;
}

/* ------------------------------------------------------------------ integration */

/* One RK4 step of h; adds the motors' torques, RK4-weighted, times weight to zeta_sum. */
static void rk4_step(Model *m, double h, double weight, double *zeta_sum) {
    double k1[N_STATES], k2[N_STATES], k3[N_STATES], k4[N_STATES], x[N_STATES];
    double z1[N_JOINTS], z2[N_JOINTS], z3[N_JOINTS], z4[N_JOINTS];
    derivatives(m, m->x, k1, z1);
    for (int k = 0; k < N_STATES; k++) x[k] = m->x[k] + 0.5 * h * k1[k];
    derivatives(m, x, k2, z2);
    for (int k = 0; k < N_STATES; k++) x[k] = m->x[k] + 0.5 * h * k2[k];
    derivatives(m, x, k3, z3);
    for (int k = 0; k < N_STATES; k++) x[k] = m->x[k] + h * k3[k];
    derivatives(m, x, k4, z4);
    for (int k = 0; k < N_STATES; k++) m->x[k] += h / 6.0 * (k1[k] + 2.0 * k2[k] + 2.0 * k3[k] + k4[k]);
    for (int i = 0; i < N_JOINTS; i++) zeta_sum[i] += weight / 6.0 * (z1[i] + 2.0 * z2[i] + 2.0 * z3[i] + z4[i]);
}

/* The RK4 sub-step the motors' gains allow (motor_root with kp, kd); the initial one without gains. */
static double law_substep(const Model *m) {
    double rate = 0.0;
    for (int i = 0; i < N_JOINTS; i++)
        if (m->motor_stiffness[i] > 0.0 || m->motor_damping[i] > 0.0)
            rate = fmax(rate, motor_root(m, i, m->motor_stiffness[i], m->motor_damping[i]));
    return rate > 0.0 ? RK4_STABLE_LAMBDA_H / rate : m->substep;
}

/* The sub-step near the stops: a joint that is at its stop, or could reach it within dt. */
static double stops_substep(const Model *m, double dt) {
    for (int j = 0; j < N_JOINTS; j++) {
        double q = m->x[THETA + j], reach = fabs(m->x[THETA_DOT + j]) * dt + 1e-3;
        if (q + reach > m->p.joint_stop_upper[j] || q - reach < m->p.joint_stop_lower[j]) return m->stop_substep;
    }
    return m->substep;
}

int model_do_step(Model *m, double dt) {
    double saved[N_STATES], zeta_sum[N_JOINTS] = {0};
    memcpy(saved, m->x, sizeof(saved));
    apply_brakes(m);
    int n = (int)ceil(dt / fmin(fmin(m->substep, law_substep(m)), stops_substep(m, dt)) - 1e-9);
    if (n < 1) n = 1;
    if (n > MAX_SUBSTEPS) n = MAX_SUBSTEPS;
    double h = dt / n;
    for (int k = 0; k < n; k++) rk4_step(m, h, 1.0 / n, zeta_sum);
    for (int k = 0; k < N_STATES; k++) {
        if (!isfinite(m->x[k])) {
            memcpy(m->x, saved, sizeof(saved));
            return -1;
        }
    }
    m->time += dt;
    model_update_outputs(m);
    for (int i = 0; i < N_JOINTS; i++) m->y.motor_torque_applied[i] = m->p.motors_locked ? 0.0 : zeta_sum[i];
    m->y.substeps = n;
    return 0;
}

/* ------------------------------------------------------------------ outputs */

/* Kinetic + gravitational energy of the arm (J), gravity along -z, potential zero at z = 0. */
static double arm_energy(const Model *m) {
    double Rw[N_JOINTS][3][3], pw[N_JOINTS][3];
    Vec6 v[N_JOINTS];
    double energy = 0.0;
    for (int i = 0; i < N_JOINTS; i++) {
        double R[3][3], p[3];
        joint_transform(i, m->x[THETA + i], R, p);
        const double *s = JOINT_AXIS[i];
        double w = m->x[THETA_DOT + i];
        int parent = JOINT_PARENT[i];
        if (parent < 0) {
            memcpy(Rw[i], R, sizeof(Rw[i]));
            memcpy(pw[i], p, sizeof(pw[i]));
            memset(v[i], 0, sizeof(Vec6));
        } else {
            mat3_mul(Rw[parent], R, Rw[i]);
            for (int k = 0; k < 3; k++)
                pw[i][k] = pw[parent][k] + Rw[parent][k][0] * p[0] + Rw[parent][k][1] * p[1] + Rw[parent][k][2] * p[2];
            motion_to_child(R, p, v[parent], v[i]);
        }
        for (int k = 0; k < 3; k++) v[i][k] += s[k] * w;
        Vec6 Iv;
        mat6_vec(m->body_inertia[i], v[i], Iv);
        for (int k = 0; k < 6; k++) energy += 0.5 * v[i][k] * Iv[k];
        /* first moment of mass h = m c: the lower-left block of the spatial inertia is m cx^T */
        const double (*I)[6] = m->body_inertia[i];
        double mass = I[3][3];
        double h[3] = {I[2][4], I[0][5], I[1][3]};  /* m cx = [[0,-mc_z,mc_y],[mc_z,0,-mc_x],[-mc_y,mc_x,0]] */
        double z = mass * pw[i][2] + Rw[i][2][0] * h[0] + Rw[i][2][1] * h[1] + Rw[i][2][2] * h[2];
        energy += m->p.gravity * z;
    }
    return energy;
}

void model_update_outputs(Model *m) {
    Outputs *y = &m->y;
    double s_theta[N_JOINTS];
    actuation(m->x + THETA, s_theta);
    belt_torques(m, m->x, y->belt_torque);
    double energy = arm_energy(m);
    for (int i = 0; i < N_JOINTS; i++) {
        y->joint_angle[i] = m->x[THETA + i];
        y->joint_velocity[i] = m->x[THETA_DOT + i];
        y->motor_angle[i] = m->x[MU + i];
        y->motor_velocity[i] = m->x[MU_DOT + i];
        double stretch = m->x[MU + i] - s_theta[i];
        energy += 0.5 * m->p.rotor_inertia[i] * m->x[MU_DOT + i] * m->x[MU_DOT + i]
                + 0.5 * m->p.belt_stiffness[i] * stretch * stretch;
    }
    y->total_energy = energy;
}
