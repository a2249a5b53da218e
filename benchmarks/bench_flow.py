"""Cost of `tdstar.flow` (and of flow + its Jacobian) on the obstacle Hamiltonian.

Over t in [0, 1] from the initial state of the kappa = 0.25 optimum (the paper's
experiment), each integrator at the smallest setting that reaches a relative error of
1e-10 in z(1) (max |z - z_ref| / max |z_ref|; reference: diffrax Dopri8 at
rtol = atol = 1e-14): symplectic ones by doubling the number of steps, adaptive diffrax
ones by tightening rtol = atol by decades. All in one run; medians after compilation,
compile time separately. Writes its section of BENCHMARKS.md.

Run: `python benchmarks/bench_flow.py`.
"""

import os
import sys

import diffrax as dfx
import jax
import jax.numpy as jnp
import optimistix as optx

import tdstar


sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), "..",
                                "examples"))
from _common import compile_and_median, machine, write_section  # noqa: E402
from chaplygin_obstacle import lower_right_path, obstacle_problem  # noqa: E402


jax.config.update("jax_enable_x64", True)  # tdstar computes in float64

TARGET = 1e-10
ARGS = {"kappa": jnp.asarray(0.25)}


def initial_state():
    bvp = obstacle_problem()
    sol = tdstar.solve(bvp, ARGS, guess=lower_right_path, steps=32,
                       root_finder=optx.Dogleg(rtol=1e-10, atol=1e-10))
    return bvp.hamiltonian, sol.zs[0]


def main():
    H, z0 = initial_state()
    ref = tdstar.flow(H, z0, 0.0, 1.0, ARGS,
                      integrator=tdstar.Adaptive(dfx.Dopri8(), rtol=1e-14, atol=1e-14,
                                                 max_steps=100000))
    scale = float(jnp.max(jnp.abs(ref)))

    def error(z1):
        return float(jnp.max(jnp.abs(z1 - ref))) / scale

    candidates = []
    for name, integrator in [
        ("GaussLegendre(5)", tdstar.GaussLegendre(5)),
        ("GaussLegendre(4)", tdstar.GaussLegendre(4)),
        ("GaussLegendre(3)", tdstar.GaussLegendre(3)),
        ("GaussLegendre(2)", tdstar.GaussLegendre(2)),
        ("GaussLegendre(1)", tdstar.GaussLegendre(1)),
        ("SymplecticEuler", tdstar.SymplecticEuler()),
    ]:
        for steps in [16 * 2**k for k in range(12)]:  # up to 32768 steps
            err = error(tdstar.flow(H, z0, 0.0, 1.0, ARGS, integrator=integrator,
                                    steps=steps))
            if err <= TARGET or steps == 32768:
                break
        candidates.append((name, integrator, steps, f"{steps} steps", err))
    for name, solver in [("Tsit5", dfx.Tsit5()), ("Dopri8", dfx.Dopri8())]:
        for k in range(6, 15):
            integrator = tdstar.Adaptive(solver, rtol=10.0**-k, atol=10.0**-k,
                                         max_steps=100000)
            traj = tdstar.integrate(H, z0, 0.0, 1.0, ARGS, integrator=integrator)
            err = error(traj.z1)
            if err <= TARGET:
                break
        label = f"rtol=atol=1e-{k} ({int(traj.stats['num_steps'])} steps)"
        candidates.append((name, integrator, None, label, err))

    rows = []
    for name, integrator, steps, label, err in candidates:
        flow = jax.jit(lambda z, a, i=integrator, s=steps: tdstar.flow(
            H, z, 0.0, 1.0, a, integrator=i, steps=s))
        jac = jax.jit(jax.jacfwd(lambda z, a, i=integrator, s=steps: tdstar.flow(
            H, z, 0.0, 1.0, a, integrator=i, steps=s)))
        c_flow, t_flow = compile_and_median(flow, z0, ARGS)
        c_jac, t_jac = compile_and_median(jac, z0, ARGS)
        rows.append((name, label, err, t_flow, t_jac, c_flow, c_jac))
        print(rows[-1], flush=True)

    reached = [r for r in rows if r[2] <= TARGET]
    best_symplectic = min((r for r in reached if "Gauss" in r[0] or "Euler" in r[0]),
                          key=lambda r: r[3], default=None)
    best_adaptive = min((r for r in reached if r[0] in ("Tsit5", "Dopri8")),
                        key=lambda r: r[3], default=None)
    lines = [
        "## Flow on the obstacle Hamiltonian (`benchmarks/bench_flow.py`)",
        "",
        f"Machine: {machine()}. Command: `python benchmarks/bench_flow.py`.",
        "",
        "t in [0, 1] from the kappa = 0.25 optimum's initial state; each integrator at",
        f"the first setting reaching relative error {TARGET:g} in z(1) (doubling steps",
        "from 16 up to 32768, or rtol = atol = 1e-6 ... 1e-14). Median of 20 runs after",
        "compilation; compile time (first call) separately.",
        "",
        "| integrator | setting | rel. error | flow | flow + jacfwd | compile flow | "
        "compile jac |",
        "| --- | --- | --- | --- | --- | --- | --- |",
    ]
    for name, label, err, t_flow, t_jac, c_flow, c_jac in rows:
        lines.append(f"| {name} | {label} | {err:.1e} | {1e3 * t_flow:.3f} ms | "
                     f"{1e3 * t_jac:.3f} ms | {c_flow:.2f} s | {c_jac:.2f} s |")
    lines.append("")
    if best_symplectic and best_adaptive:
        ratio = best_symplectic[3] / best_adaptive[3]
        lines.append(
            f"Best symplectic ({best_symplectic[0]}) / best adaptive "
            f"({best_adaptive[0]}) at {TARGET:g}: {ratio:.2f}x (goal: at most 2x). "
            f"Flow + Jacobian of the best symplectic: {1e3 * best_symplectic[4]:.2f} ms "
            "(goal: under 1 ms)."
        )
    write_section("bench_flow", "\n".join(lines))
    print("\n".join(lines))


if __name__ == "__main__":
    main()
