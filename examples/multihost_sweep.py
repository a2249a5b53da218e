"""A `tdstar.sweep` over the devices of several processes (hosts), with JAX's
multi-controller runtime (`jax.distributed`).

On a cluster, run the same command on every host, with its own `--process-id`:

    python examples/multihost_sweep.py --coordinator host0:1234 --processes 4 \
        --process-id i

To try it on one machine, `--local N` starts N processes here, each with two CPU
devices and gloo collectives, and checks that every process gets the same costs as a
single-process sweep:

    python examples/multihost_sweep.py --local 2

Every process calls `tdstar.sweep` with the same arguments; each solves the share of
the batch on its own devices, and `process_allgather` gives every process all values.
"""

import argparse
import os
import subprocess
import sys


HERE = os.path.dirname(os.path.abspath(__file__))


def worker(coordinator, processes, process_id, local_devices):
    if local_devices:
        # CPU "devices" for trying the recipe on one machine.
        os.environ["XLA_FLAGS"] = (
            f"--xla_force_host_platform_device_count={local_devices}"
        )
    import jax

    jax.config.update("jax_enable_x64", True)  # tdstar computes in float64
    if local_devices:
        jax.config.update("jax_cpu_collectives_implementation", "gloo")
    # Before anything else touches the devices.
    jax.distributed.initialize(coordinator_address=coordinator,
                               num_processes=processes, process_id=process_id)
    import jax.numpy as jnp
    import numpy as np
    from jax.experimental import multihost_utils

    import tdstar

    sys.path.insert(0, HERE)
    from chaplygin_obstacle import obstacle_problem
    from kappa_sweep import start_solution

    bvp = obstacle_problem()
    start = start_solution(bvp)  # kappa = 0.5, solved on every process alike
    kappas = jnp.linspace(0.5, 0.4, 10)
    # Independent solves, sharded over every process's devices (the default
    # `devices=None` is all of `jax.devices()`).
    sols = tdstar.sweep(bvp, {"kappa": kappas}, guess=start,
                        mode=tdstar.Independent())
    cost = np.asarray(multihost_utils.process_allgather(sols.cost, tiled=True))
    converged = np.asarray(multihost_utils.process_allgather(sols.converged,
                                                             tiled=True))
    print(f"process {process_id}: {len(jax.devices())} devices "
          f"({len(jax.local_devices())} here), {int(converged.sum())}/{converged.size} "
          f"converged", flush=True)
    return kappas, cost, converged


def launch_local(n):
    """Start `n` worker processes on this machine and compare with one process."""
    port = 20000 + os.getpid() % 10000
    commands = [
        [sys.executable, __file__, "--coordinator", f"localhost:{port}",
         "--processes", str(n), "--process-id", str(i), "--local-devices", "2",
         "--print-costs"]
        for i in range(n)
    ]
    procs = [subprocess.Popen(c, stdout=subprocess.PIPE, text=True) for c in commands]
    outputs = [p.communicate(timeout=900)[0] for p in procs]
    if any(p.returncode for p in procs):
        sys.exit("a worker failed: " + " / ".join(outputs))
    import jax
    import jax.numpy as jnp
    import numpy as np

    import tdstar

    jax.config.update("jax_enable_x64", True)  # tdstar computes in float64
    sys.path.insert(0, HERE)
    from chaplygin_obstacle import obstacle_problem
    from kappa_sweep import start_solution

    bvp = obstacle_problem()
    single = tdstar.sweep(bvp, {"kappa": jnp.linspace(0.5, 0.4, 10)},
                          guess=start_solution(bvp), mode=tdstar.Independent())
    for out in outputs:
        lines = out.strip().splitlines()  # (gloo logs its connections on stdout)
        print(next(line for line in lines if line.startswith("process ")))
        costs = np.array([float(v) for v in lines[-1].split()])
        difference = np.max(np.abs(costs - np.asarray(single.cost)))
        print(f"  max |cost - single-process cost| = {difference:.1e}")
        if difference > 1e-12:
            sys.exit("the multi-process sweep differs from the single-process one")


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--coordinator", help="host:port of process 0")
    parser.add_argument("--processes", type=int)
    parser.add_argument("--process-id", type=int)
    parser.add_argument("--local", type=int, metavar="N",
                        help="start N processes on this machine and check them")
    parser.add_argument("--local-devices", type=int, default=0,
                        help=argparse.SUPPRESS)
    parser.add_argument("--print-costs", action="store_true", help=argparse.SUPPRESS)
    options = parser.parse_args(argv)
    if options.local:
        launch_local(options.local)
        return
    if options.coordinator is None or options.processes is None or \
            options.process_id is None:
        parser.error("give --coordinator, --processes and --process-id, or --local N")
    kappas, cost, converged = worker(options.coordinator, options.processes,
                                     options.process_id, options.local_devices)
    if options.print_costs:
        print(" ".join(repr(float(c)) for c in cost))
    elif options.process_id == 0:
        for k, c, ok in zip(kappas, cost, converged):
            print(f"kappa = {float(k):.4f}  J = {c:.9f}  converged = {bool(ok)}")


if __name__ == "__main__":
    main()
