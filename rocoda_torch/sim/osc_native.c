/* The physics substeps of one control step of torque-driven arms, with their operational-space law
 * computed in C between mj_step1 and mj_step2.
 *
 * controller.py's ArmController is the reference: `_law_matrix` and `substep` there are the law written
 * out in numpy, and this file computes the same law (the same matrices, refreshed at the same substeps,
 * the same clipping and gearing). In Python each 2 ms substep costs tens of small numpy calls; here a
 * control step is one call. native.py compiles this file against the installed MuJoCo and falls back to
 * the Python law where no C compiler is found.
 */
#include <math.h>
#include <string.h>

#include <mujoco/mujoco.h>

#define ROCODA_MAXDOF 16
#define ROCODA_RIDGE 1e-9 /* keeps the task-space inverses finite at a singular configuration */

typedef struct {
  int n;          /* the arm's joints (and its torque actuators) */
  int site;       /* the tool site */
  int refresh;    /* substeps between two computations of the law's matrices */
  int joint_mode; /* 1: joint targets (joint-space PD), 0: the end-effector pose goal */
  int geared;     /* 1: divide the torques by the actuators' gears */
  const int* qadr; /* n: qpos addresses of the joints */
  const int* dadr; /* n: dof addresses */
  const int* act;  /* n: actuator ids */
  const double* tau_lo;     /* n: control range, -inf where unlimited */
  const double* tau_hi;     /* n */
  const double* gear;       /* n */
  const double* q_rest;     /* n: the null-space pull's target */
  const double* goal_pos;   /* 3: the pose goal's position */
  const double* rot_error;  /* 3 x 9: the orientation error, linear in the tool's rotation matrix */
  const double* joint_goal; /* n: joint targets in joint mode */
  double kp, null_kp, vel_gain, null_kd, joint_kp;
  double* law;  /* n x (12 + 3n + 1): torques = law @ (tool pos, tool rot, q, qd, bias forces, 1) */
  double* mass; /* nv x nv scratch */
  double* jac;  /* 6 x nv scratch: translation rows, then rotation rows */
} rocoda_arm;

/* Inverse of an n x n matrix by Gauss-Jordan elimination with partial pivoting; a is overwritten. */
static void invert(double* a, double* inv, int n) {
  for (int i = 0; i < n; i++)
    for (int j = 0; j < n; j++) inv[i * n + j] = (i == j) ? 1.0 : 0.0;
  for (int c = 0; c < n; c++) {
    int p = c;
    for (int r = c + 1; r < n; r++)
      if (fabs(a[r * n + c]) > fabs(a[p * n + c])) p = r;
    if (p != c) {
      for (int j = 0; j < n; j++) {
        double t = a[c * n + j];
        a[c * n + j] = a[p * n + j];
        a[p * n + j] = t;
        t = inv[c * n + j];
        inv[c * n + j] = inv[p * n + j];
        inv[p * n + j] = t;
      }
    }
    double d = 1.0 / a[c * n + c];
    for (int j = 0; j < n; j++) {
      a[c * n + j] *= d;
      inv[c * n + j] *= d;
    }
    for (int r = 0; r < n; r++) {
      if (r == c) continue;
      double f = a[r * n + c];
      if (f == 0.0) continue;
      for (int j = 0; j < n; j++) {
        a[r * n + j] -= f * a[c * n + j];
        inv[r * n + j] -= f * inv[c * n + j];
      }
    }
  }
}

static void full_mass(const mjModel* m, const mjData* d, double* dst) {
#if mjVERSION_HEADER >= 4000000
  mj_fullM(m, d, dst);
#else
  mj_fullM(m, dst, d->qM);
#endif
}

/* The law's matrix at the current state: controller.py's ArmController._law_matrix. */
static void law_matrix(const mjModel* m, const mjData* d, rocoda_arm* a) {
  const int n = a->n, nv = m->nv, cols = 12 + 3 * n + 1;
  double M[ROCODA_MAXDOF * ROCODA_MAXDOF];
  double* W = a->law;
  full_mass(m, d, a->mass);
  for (int i = 0; i < n; i++)
    for (int j = 0; j < n; j++) M[i * n + j] = a->mass[a->dadr[i] * nv + a->dadr[j]];
  memset(W, 0, sizeof(double) * n * cols);
  for (int i = 0; i < n; i++) W[i * cols + 12 + 2 * n + i] = 1.0; /* the bias forces, compensated */

  if (a->joint_mode) { /* M (kp (q_goal - q) - kd qd) */
    const double kd = 2.0 * sqrt(a->joint_kp);
    for (int i = 0; i < n; i++) {
      double c = 0.0;
      for (int j = 0; j < n; j++) {
        W[i * cols + 12 + j] = -a->joint_kp * M[i * n + j];
        W[i * cols + 12 + n + j] = -kd * M[i * n + j];
        c += M[i * n + j] * a->joint_goal[j];
      }
      W[i * cols + cols - 1] = a->joint_kp * c;
    }
    return;
  }

  double J[6 * ROCODA_MAXDOF], X[ROCODA_MAXDOF * 6], L[ROCODA_MAXDOF * ROCODA_MAXDOF];
  double col[ROCODA_MAXDOF], sol[ROCODA_MAXDOF];
  mj_jacSite(m, d, a->jac, a->jac + 3 * nv, a->site);
  for (int r = 0; r < 6; r++)
    for (int j = 0; j < n; j++) J[r * n + j] = a->jac[r * nv + a->dadr[j]];
  /* X = M^-1 J^T (n x 6); M is a mass matrix, symmetric positive definite. */
  memcpy(L, M, sizeof(double) * n * n);
  mju_cholFactor(L, n, mjMINVAL);
  for (int r = 0; r < 6; r++) {
    for (int j = 0; j < n; j++) col[j] = J[r * n + j];
    mju_cholSolve(sol, L, col, n);
    for (int j = 0; j < n; j++) X[j * 6 + r] = sol[j];
  }
  /* The inverse task-space inertia J X, and its block-diagonal part (position and orientation
   * decoupled, robosuite's default), each inverted. */
  double P[36], B[36], lam[36], lam_pr[36];
  for (int r = 0; r < 6; r++)
    for (int c = 0; c < 6; c++) {
      double s = 0.0;
      for (int j = 0; j < n; j++) s += J[r * n + j] * X[j * 6 + c];
      P[r * 6 + c] = s + (r == c ? ROCODA_RIDGE : 0.0);
      B[r * 6 + c] = ((r < 3) == (c < 3)) ? P[r * 6 + c] : 0.0;
    }
  invert(P, lam, 6);
  invert(B, lam_pr, 6);
  /* A (n x 6): torques per unit pose error. */
  double A[ROCODA_MAXDOF * 6];
  for (int j = 0; j < n; j++)
    for (int c = 0; c < 3; c++) {
      double sp = 0.0, sr = 0.0;
      for (int k = 0; k < 3; k++) {
        sp += J[k * n + j] * lam_pr[k * 6 + c];
        sr += J[(3 + k) * n + j] * lam_pr[(3 + k) * 6 + 3 + c];
      }
      A[j * 6 + c] = a->kp * sp;
      A[j * 6 + 3 + c] = a->kp * sr;
    }
  /* The null-space pull, projected: null = (I - J^T lam X^T) M. */
  double T[6 * ROCODA_MAXDOF], Q[ROCODA_MAXDOF * ROCODA_MAXDOF], N[ROCODA_MAXDOF * ROCODA_MAXDOF];
  for (int r = 0; r < 6; r++)
    for (int j = 0; j < n; j++) {
      double s = 0.0;
      for (int c = 0; c < 6; c++) s += lam[r * 6 + c] * X[j * 6 + c];
      T[r * n + j] = s;
    }
  for (int i = 0; i < n; i++)
    for (int j = 0; j < n; j++) {
      double s = 0.0;
      for (int r = 0; r < 6; r++) s += J[r * n + i] * T[r * n + j];
      Q[i * n + j] = (i == j ? 1.0 : 0.0) - s;
    }
  for (int i = 0; i < n; i++)
    for (int j = 0; j < n; j++) {
      double s = 0.0;
      for (int k = 0; k < n; k++) s += Q[i * n + k] * M[k * n + j];
      N[i * n + j] = s;
    }
  for (int i = 0; i < n; i++) {
    double* w = W + i * cols;
    for (int c = 0; c < 3; c++) w[c] = -A[i * 6 + c];
    for (int k = 0; k < 9; k++) {
      double s = 0.0;
      for (int c = 0; c < 3; c++) s += A[i * 6 + 3 + c] * a->rot_error[c * 9 + k];
      w[3 + k] = s;
    }
    double constant = 0.0;
    for (int c = 0; c < 3; c++) constant += A[i * 6 + c] * a->goal_pos[c];
    double pull = 0.0;
    for (int j = 0; j < n; j++) {
      double damping = 0.0;
      for (int c = 0; c < 6; c++) damping += A[i * 6 + c] * J[c * n + j];
      w[12 + j] = -a->null_kp * N[i * n + j];
      w[12 + n + j] = a->vel_gain * damping - a->null_kd * N[i * n + j];
      pull += N[i * n + j] * a->q_rest[j];
    }
    w[cols - 1] = constant + a->null_kp * pull;
  }
}

/* The arm's torques at this substep from its law: controller.py's ArmController.substep. */
static void torques(const mjModel* m, mjData* d, const rocoda_arm* a) {
  const int n = a->n, cols = 12 + 3 * n + 1;
  double z[12 + 3 * ROCODA_MAXDOF + 1];
  memcpy(z, d->site_xpos + 3 * a->site, sizeof(double) * 3);
  memcpy(z + 3, d->site_xmat + 9 * a->site, sizeof(double) * 9);
  for (int j = 0; j < n; j++) {
    z[12 + j] = d->qpos[a->qadr[j]];
    z[12 + n + j] = d->qvel[a->dadr[j]];
    z[12 + 2 * n + j] = d->qfrc_bias[a->dadr[j]];
  }
  z[cols - 1] = 1.0;
  for (int i = 0; i < n; i++) {
    const double* w = a->law + i * cols;
    double tau = 0.0;
    for (int c = 0; c < cols; c++) tau += w[c] * z[c];
    tau = fmin(fmax(tau, a->tau_lo[i]), a->tau_hi[i]);
    if (a->geared) tau /= a->gear[i];
    d->ctrl[a->act[i]] = tau;
  }
  (void)m;
}

/* `nsub` physics substeps: mj_step1, every arm's torques, mj_step2. The controls of each substep are
 * copied to `ctrl_log` (nsub x nu) when it is not NULL. Returns 0, or -1 for an arm that is too large. */
int rocoda_torque_substeps(const mjModel* m, mjData* d, rocoda_arm* arms, int narms, int nsub,
                           double* ctrl_log) {
  for (int a = 0; a < narms; a++)
    if (arms[a].n > ROCODA_MAXDOF || arms[a].n < 1 || arms[a].refresh < 1) return -1;
  for (int k = 0; k < nsub; k++) {
    mj_step1(m, d);
    for (int a = 0; a < narms; a++) {
      if (k % arms[a].refresh == 0) law_matrix(m, d, &arms[a]);
      torques(m, d, &arms[a]);
    }
    if (ctrl_log) memcpy(ctrl_log + (size_t)k * m->nu, d->ctrl, sizeof(double) * m->nu);
    mj_step2(m, d);
  }
  return 0;
}

/* The law's matrix at the current state, for tests that compare it with controller.py's. */
int rocoda_law_matrix(const mjModel* m, const mjData* d, rocoda_arm* arm) {
  if (arm->n > ROCODA_MAXDOF || arm->n < 1) return -1;
  law_matrix(m, d, arm);
  return 0;
}
