"""The compiled reference of bench_bounds.py: the barrier homotopy of the minimum-time
double integrator as CasADi-generated C, driven by a continuation written in C.

The problem of bench_bounds.py in the rescaled time s in [0, 1] (z = (x, v, px, pv),
z' = T f(z) with f = (v, u, 0, -px), u = pv / (epsilon + sqrt(epsilon^2 + pv^2))):
one shooting segment of 4 DOP853 steps (the tableau tdstar's `RungeKutta` uses, read
from diffrax) with its Jacobian in (z, T), and H with its gradient, are written in
CasADi's symbolic language, code-generated and compiled with `gcc -O3
-march=native`. Beside them, in C, the multiple shooting of tdstar's 8 x 4
configuration (8 segments, start and end fixed, T the last of the 31 unknowns,
H(z(1)) = 0 the last equation: the same unknowns and equations as tdstar's) and the
continuation over the epsilons: at each epsilon Newton's method with a fresh dense
Jacobian every iteration (Gaussian elimination with partial pivoting), from the
previous epsilon's solution, until every correction is within `tol (1 + |u_i|)`.
One call from Python does the whole homotopy.

Needs `pip install casadi` and a C compiler (benchmark-only).
"""

import ctypes
import os
import subprocess
import tempfile

import numpy as np


SEGMENTS, STEPS = 8, 4
NU = 2 + 4 * (SEGMENTS - 1) + 1


def generate_c(workdir, filename, *functions):
    """CasADi's C code of `functions` in `workdir/filename` (its code generator
    writes into the current directory)."""
    import casadi as ca

    gen = ca.CodeGenerator(filename, {"with_header": False})
    for fn in functions:
        gen.add(fn)
    cwd = os.getcwd()
    os.chdir(workdir)
    try:
        gen.generate()
    finally:
        os.chdir(cwd)
    return os.path.join(workdir, filename)


def dop853_tableau():
    """DOP853's (c, a, b) from diffrax, with the stages a fixed step needs (those of
    tdstar's `RungeKutta`)."""
    import diffrax as dfx

    from tdstar._integrators.runge_kutta import _stages

    return _stages(dfx.Dopri8)


def _programs(workdir, d):
    import casadi as ca

    z = ca.SX.sym("z", 4)
    eps, T, sigma = ca.SX.sym("eps"), ca.SX.sym("T"), ca.SX.sym("sigma")
    x, v, px, pv = (z[i] for i in range(4))
    u = pv / (eps + ca.sqrt(eps**2 + pv**2))
    H = px * v + pv * u - 1 + eps * ca.log(1 - u**2)
    # The vector field in s, scaled by T (u maximises H: dH/dpv = u exactly).
    field = ca.Function("field", [z, eps, T], [T * ca.vertcat(v, u, 0, -px)])
    c, a, b = dop853_tableau()
    zz = z
    for _ in range(STEPS):
        ks = []
        for _ci, row in zip(c, a):
            zi = zz
            for j, aij in row:
                zi = zi + sigma * aij * ks[j]
            ks.append(field(zi, eps, T))
        for i, bi in b:
            zz = zz + sigma * bi * ks[i]
    wrt = ca.vertcat(z, T)
    segment = ca.Function("segment", [z, eps, T, sigma],
                          [zz, ca.densify(ca.jacobian(zz, wrt))])
    hamiltonian = ca.Function("hamiltonian", [z, eps],
                              [H, ca.densify(ca.gradient(H, z))])
    generate_c(workdir, "homotopy.c", segment, hamiltonian)
    driver = os.path.join(workdir, "driver.c")
    with open(driver, "w") as f:
        f.write(DRIVER_C % {"segments": SEGMENTS, "steps": STEPS, "d": repr(float(d)),
                           "lu_solve": LU_SOLVE_C})
    so_file = os.path.join(workdir, "homotopy.so")
    subprocess.run(["gcc", "-O3", "-march=native", "-fPIC", "-shared",
                    os.path.join(workdir, "homotopy.c"), driver, "-o", so_file, "-lm"],
                   check=True)
    lib = ctypes.CDLL(so_file)
    lib.homotopy.restype = ctypes.c_int
    p = ctypes.POINTER(ctypes.c_double)
    lib.homotopy.argtypes = [p, p, ctypes.c_int, ctypes.c_double, ctypes.c_int, p,
                             ctypes.POINTER(ctypes.c_int)]
    return lib


LU_SOLVE_C = r"""
/* Solves A x = b in place (b becomes x): Gaussian elimination with partial
   pivoting, A row-major n x n. Returns 1 if A is singular. */
static int lu_solve(double* A, double* b, int n) {
  for (int k = 0; k < n; k++) {
    int p = k; double best = fabs(A[k * n + k]);
    for (int i = k + 1; i < n; i++) if (fabs(A[i * n + k]) > best) { best = fabs(A[i * n + k]); p = i; }
    if (best == 0) return 1;
    if (p != k) {
      for (int j = 0; j < n; j++) { double t = A[k * n + j]; A[k * n + j] = A[p * n + j]; A[p * n + j] = t; }
      double t = b[k]; b[k] = b[p]; b[p] = t;
    }
    for (int i = k + 1; i < n; i++) {
      double f = A[i * n + k] / A[k * n + k];
      if (f == 0) continue;
      for (int j = k; j < n; j++) A[i * n + j] -= f * A[k * n + j];
      b[i] -= f * b[k];
    }
  }
  for (int i = n - 1; i >= 0; i--) {
    double s = b[i];
    for (int j = i + 1; j < n; j++) s -= A[i * n + j] * b[j];
    b[i] = s / A[i * n + i];
  }
  return 0;
}
"""


DRIVER_C = r"""
/* Multiple shooting in s in [0, 1] around the generated `segment` and `hamiltonian`,
   and the continuation over epsilon; the unknowns: (px, pv) at s = 0, the states at
   the interior nodes, T. */
#include <math.h>
#include <string.h>
typedef long long int casadi_int;
int segment(const double** arg, double** res, casadi_int* iw, double* w, int mem);
int hamiltonian(const double** arg, double** res, casadi_int* iw, double* w, int mem);
#define SEG %(segments)d
#define STEPS %(steps)d
#define NU (2 + 4 * (SEG - 1) + 1)
static double work[100000];
static casadi_int iwork[10000];
static const double* arg[1000];
static double* res[1000];

%(lu_solve)s
/* Newton at one epsilon from u; returns the iterations, or -1 (singular), or
   max_iter + 1 (not converged). */
static int newton(double* u, double eps, double tol, int max_iter) {
  static double A[NU * NU], r[NU], z[4], z1[4], jac[20], H, gH[4];
  double sigma = 1.0 / (SEG * STEPS);
  for (int it = 0; it <= max_iter; it++) {
    memset(A, 0, sizeof(A));
    double T = u[NU - 1];
    for (int k = 0; k < SEG; k++) {
      const double* node;
      if (k == 0) { z[0] = 0.0; z[1] = 0.0; z[2] = u[0]; z[3] = u[1]; node = z; }
      else node = u + 2 + 4 * (k - 1);
      arg[0] = node; arg[1] = &eps; arg[2] = &T; arg[3] = &sigma;
      res[0] = z1; res[1] = jac;  /* jac column-major, 4 x 5: d z1 / d (z, T) */
      if (segment(arg, res, iwork, work, 0)) return -1;
      int col0 = k == 0 ? 0 : 2 + 4 * (k - 1), ncols = k == 0 ? 2 : 4, skip = k == 0 ? 2 : 0;
      if (k < SEG - 1) {
        for (int i = 0; i < 4; i++) {
          int row = 4 * k + i;
          r[row] = z1[i] - u[2 + 4 * k + i];
          for (int j = 0; j < ncols; j++) A[row * NU + col0 + j] = jac[(skip + j) * 4 + i];
          A[row * NU + NU - 1] = jac[4 * 4 + i];
          A[row * NU + 2 + 4 * k + i] -= 1.0;
        }
      } else {
        /* x(1) = d, v(1) = 0, H(z(1)) = 0 */
        arg[0] = z1; arg[1] = &eps; res[0] = &H; res[1] = gH;
        if (hamiltonian(arg, res, iwork, work, 0)) return -1;
        int row0 = 4 * (SEG - 1);
        r[row0] = z1[0] - %(d)s; r[row0 + 1] = z1[1]; r[row0 + 2] = H;
        for (int j = 0; j < ncols + 1; j++) {
          int col = j < ncols ? col0 + j : NU - 1, jj = j < ncols ? skip + j : 4;
          A[row0 * NU + col] = jac[jj * 4 + 0];
          A[(row0 + 1) * NU + col] = jac[jj * 4 + 1];
          double s = 0;
          for (int i = 0; i < 4; i++) s += gH[i] * jac[jj * 4 + i];
          A[(row0 + 2) * NU + col] = s;
        }
      }
    }
    if (it == max_iter) return max_iter + 1;
    if (lu_solve(A, r, NU)) return -1;
    int small = 1;
    for (int i = 0; i < NU; i++) {
      if (fabs(r[i]) > tol * (1 + fabs(u[i]))) small = 0;
      u[i] -= r[i];
    }
    if (small) return it + 1;
  }
  return max_iter + 1;
}

/* The homotopy: each epsilon from the previous one's solution; T_out[i] the
   horizon at eps[i], iters[i] its Newton iterations. Returns 0, or the index + 1
   of the first epsilon that failed. */
int homotopy(double* u, const double* eps, int n, double tol, int max_iter,
             double* T_out, int* iters) {
  for (int i = 0; i < n; i++) {
    int it = newton(u, eps[i], tol, max_iter);
    iters[i] = it;
    T_out[i] = u[NU - 1];
    if (it < 0 || it > max_iter) return i + 1;
  }
  return 0;
}
"""


class CasadiHomotopy:
    """The compiled homotopy: `CasadiHomotopy(d)(u0, epsilons)` -> `(T per epsilon,
    Newton iterations per epsilon)`; `u0` from `unknowns(solution)`."""

    def __init__(self, d, tol=1e-8, max_iter=20):
        self._dir = tempfile.TemporaryDirectory()
        self.lib = _programs(self._dir.name, d)
        self.tol, self.max_iter = tol, max_iter

    @staticmethod
    def unknowns(zs, T):
        """The C unknowns from tdstar's node states `zs` (the 8 + 1 nodes)."""
        zs = np.asarray(zs)
        return np.concatenate([zs[0, 2:], zs[1:SEGMENTS].reshape(-1), [float(T)]])

    def __call__(self, u0, epsilons):
        u = np.array(u0, dtype=np.float64)
        eps = np.ascontiguousarray(epsilons, dtype=np.float64)
        T = np.zeros(eps.size)
        iters = np.zeros(eps.size, dtype=np.int32)
        p = ctypes.POINTER(ctypes.c_double)
        status = self.lib.homotopy(u.ctypes.data_as(p), eps.ctypes.data_as(p),
                                   eps.size, self.tol, self.max_iter,
                                   T.ctypes.data_as(p),
                                   iters.ctypes.data_as(ctypes.POINTER(ctypes.c_int)))
        if status:
            raise RuntimeError(f"the C homotopy failed at epsilon {eps[status - 1]:g}")
        return T, iters
