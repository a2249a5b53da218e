"""Long-time behaviour: the error in H over 10^5 steps, symplectic against explicit.

The Chaplygin sleigh's optimal-control Hamiltonian (section 4.6, b = 1) on an orbit that
stays bounded over t in [0, 1000] (found by a search; most orbits of this Hamiltonian
grow without bound), h = 0.01: implicit midpoint (Gauss-Legendre, 1 stage) and Heun's
method are both of order 2, but only the symplectic one keeps the energy error bounded.
The same comparison is asserted in tests/test_symplectic.py.

Run: `python examples/long_time_energy.py [--out docs/figures]`.
"""

import argparse
import os

import diffrax as dfx
import jax
import jax.numpy as jnp
import numpy as np

import tdstar


jax.config.update("jax_enable_x64", True)  # tdstar computes in float64

SLEIGH = tdstar.chaplygin_sleigh(m=1.0, J=1.0, b=1.0)
Z0 = jnp.array([0.05, 0.4, -0.2, 8.4, 0.2, -0.9, -0.1, 0.03, 0.0, 0.2])
TS = jnp.linspace(0.0, 1000.0, 201)[1:]  # 200 intervals x 500 steps = 10^5 steps


def energy_error(integrator):
    zs = tdstar.flow(SLEIGH, Z0, 0.0, TS, integrator=integrator, steps=500)
    return np.asarray(jax.vmap(SLEIGH)(zs) - SLEIGH(Z0))


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--out", default=os.path.join("docs", "figures"))
    options = parser.parse_args(argv)
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    curves = {
        "Gauss-Legendre 1 stage (implicit midpoint, symplectic)":
            energy_error(tdstar.GaussLegendre(1)),
        "Heun (explicit, order 2)": energy_error(tdstar.Adaptive(dfx.Heun())),
    }
    fig, ax = plt.subplots(figsize=(7, 4))
    for (name, err), colour in zip(curves.items(), ["tab:blue", "tab:red"]):
        ax.semilogy(np.asarray(TS), np.abs(err), color=colour, label=name)
        print(f"{name}: max |H - H0| over [0, 500] {np.abs(err[:100]).max():.2e}, "
              f"over [500, 1000] {np.abs(err[100:]).max():.2e}")
    ax.set_xlabel("$t$ (step $h = 0.01$, $10^5$ steps)")
    ax.set_ylabel("$|H(z(t)) - H(z_0)|$")
    ax.set_title("Chaplygin sleigh: energy error over $10^5$ steps")
    ax.legend(fontsize=8)
    os.makedirs(options.out, exist_ok=True)
    path = os.path.join(options.out, "energy_drift.png")
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    print("wrote", path)


if __name__ == "__main__":
    main()
