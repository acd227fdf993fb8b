"""beltarm sweep: belt-gain weight variants x perturbed plants x trajectories, each a lock-step
co-simulation, as Dask tasks.

    beltarm sweep --trajectory NAME[,NAME] --plants nominal,kmu0.8,kmu1.2,payload0.8,payload1.2
                  --variants FILE.json [--workers N | --scheduler ADDR] [--json]

FILE.json is a list of ``beltarmd.planning.belt_lqr.BeltWeights`` overrides (objects; ``{}`` is the
defaults), as ``tools/bench_tracking.py --belt-weights`` takes one. The task graph: one plant FMU per
perturbed plant (``beltarm fmu build`` of the config with every belt's kappa x F for ``kmuF``, the payload
F kg for ``payloadF``), the belt gains of each (trajectory, variant) (``belt_lqr.with_belt_gains``, in
memory), then its co-simulation on each plant (``beltarmd.plant.cosim.cosimulate`` with ``--feedback
belt_lqr``, errors against the plant's truth), in the same task: the gains never travel between workers.
Every task is deterministic, so the rows
are the same whatever the worker count; they are sorted by trajectory, plant, variant.

Where the tasks run: ``beltarmd.cli.dask_tasks`` (``--workers N``: a ``dask.distributed.LocalCluster`` of N
worker processes on 127.0.0.1, default the machine's cores, 1 the synchronous scheduler in this process;
``--scheduler tcp://HOST:PORT``: the ``dask scheduler`` there; the plant FMUs are built in a temporary
directory of this machine that every worker must see). A progress bar goes to stderr (``--quiet`` none).

``--json`` prints ``{"rows": [{"trajectory", "plant", "variant", "rms_mrad", "final_mrad",
"residual_mrad", "max_motor_torque_Nm", ...}], "wall_s", "workers"}``; a row's figure that a run did not
produce (a run that faulted or did not end) is null, and ``goal_state`` / ``reason`` say why.
"""
from __future__ import annotations

import json
import math
import re
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from ..errors import BeltarmError
from . import dask_tasks

PLANT = re.compile(r"^(nominal|kmu|payload)(\d+(?:\.\d*)?)?$")


def add_parser(p):
    p.add_argument("--trajectory", default="paper_actuation", metavar="NAME[,NAME]",
                   help="comma-separated trajectory names of the library (default paper_actuation)")
    p.add_argument("--plants", default="nominal", metavar="PLANT[,PLANT]",
                   help="nominal, kmuF (every belt's stiffness x F), payloadF (payload F kg); default nominal")
    p.add_argument("--variants", metavar="FILE.json",
                   help="a JSON list of BeltWeights overrides (default: one variant, the defaults)")
    dask_tasks.add_options(p)
    p.add_argument("--config", help="arm description YAML (default: config/beltarm.yaml)")
    p.add_argument("--json", action="store_true", help="one JSON object: rows, wall_s, workers")
    p.add_argument("--quiet", action="store_true", help="no progress bar")


def parse_plants(text: str) -> list[tuple[str, str | None, float | None]]:
    """[(label, what, factor)]: what None for the nominal plant, "K_mu" or "payload" with its factor."""
    out = []
    for label in (s.strip() for s in text.split(",")):
        m = PLANT.match(label)
        if not m or (m.group(1) == "nominal") != (m.group(2) is None):
            raise BeltarmError(f"--plants: {label!r} is not nominal, kmuF or payloadF (e.g. kmu0.8, payload1.2)")
        kind, factor = m.group(1), None if m.group(2) is None else float(m.group(2))
        if factor is not None and not (math.isfinite(factor) and factor > 0):
            raise BeltarmError(f"--plants: {label!r}: the factor must be positive")
        out.append((label, {"nominal": None, "kmu": "K_mu", "payload": "payload"}[kind], factor))
    if len({p[0] for p in out}) != len(out):
        raise BeltarmError("--plants: a plant is named twice")
    return out


def parse_variants(path) -> list[dict]:
    from ..planning.belt_lqr import BeltWeights
    if path is None:
        return [{}]
    try:
        variants = json.loads(Path(path).read_text())
    except (OSError, ValueError) as exc:
        raise BeltarmError(f"--variants {path}: {exc}") from None
    if not isinstance(variants, list) or not variants or not all(isinstance(v, dict) for v in variants):
        raise BeltarmError(f"--variants {path}: a non-empty JSON list of objects (BeltWeights overrides)")
    for i, v in enumerate(variants):
        try:
            BeltWeights(**v)
        except TypeError as exc:
            raise BeltarmError(f"--variants {path}: variant {i}: {exc}") from None
    return variants


# ------------------------------------------------------------------ the tasks (module level: picklable)
def build_plant(config_path, what: str | None, factor: float | None, directory: str) -> str | None:
    """The plant FMU of a perturbed plant (None: the config's own), built with ``beltarm fmu build``."""
    import yaml

    from ..description.config import load_config
    if what is None:
        return None
    config = load_config(config_path)
    data = yaml.safe_load(Path(config.path).read_text())
    data["robot"]["urdf"] = str((Path(config.path).parent / data["robot"]["urdf"]).resolve())
    data["control"]["trajectory_dir"] = str(config.trajectory_dir)
    if what == "K_mu":
        for chain in data["belt_chains"]:
            for stage in chain["stages"]:
                stage["kappa_N"] = stage["kappa_N"] * factor
    else:
        data["robot"]["payload_kg"] = factor
    tag = f"{what}-{factor:g}"
    override = Path(directory) / f"override-{tag}.yaml"
    override.write_text(yaml.safe_dump(data, sort_keys=False))
    fmu = Path(directory) / f"beltarm-{tag}.fmu"
    proc = subprocess.run([sys.executable, "-m", "beltarmd.cli.beltarm", "fmu", "build", "--config", str(override),
                           "--output", str(fmu)], capture_output=True, text=True)
    if proc.returncode != 0:
        raise BeltarmError(f"the plant FMU {tag} did not build: {proc.stderr.strip()[-500:]}")
    return str(fmu)


def belt_trajectory(config_path, name: str, weights: dict):
    """The trajectory ``name`` with its belt gains rebuilt in memory for these BeltWeights overrides."""
    from ..description.config import load_config
    from ..planning.belt_lqr import BeltWeights, with_belt_gains
    from ..planning.library import TrajectoryLibrary
    config = load_config(config_path)
    return with_belt_gains(config, TrajectoryLibrary(config=config).load(name, belt=False), BeltWeights(**weights))


def cosim_row(config_path, trajectory, name: str, plant: str, variant: int, fmu) -> dict:
    """One lock-step co-simulation with the belt-aware law: the row's figures (mrad, Nm)."""
    import numpy as np

    from ..description.config import load_config
    from ..plant.cosim import cosimulate
    config = load_config(config_path)
    result = cosimulate(config, trajectory, name=name, fmu_path=fmu, feedback=None)
    r = result.report

    def mrad(value):
        return None if value is None or not np.isfinite(value) else 1e3 * float(value)
    residual = result.residual_vibration()["residual_vibration_rad"]
    torque = r.get("max_motor_torque_Nm")
    return {"trajectory": name, "plant": plant, "variant": variant, "rms_mrad": mrad(r.get("rms_error_rad")),
            "final_mrad": mrad(r.get("final_error_rad")), "residual_mrad": mrad(residual),
            "max_motor_torque_Nm": None if torque is None or not np.isfinite(torque) else float(torque),
            "feedback": r.get("feedback"), "goal_state": result.goal_state, "reason": result.goal_reason,
            "faults": [str(f) for f in result.faults]}


def variant_rows(config_path, name: str, i: int, weights: dict, fmus: list, row=None) -> list[dict]:
    """The rows of one (trajectory, variant): its belt gains, then a co-simulation on each plant of ``fmus``
    ([(label, FMU path)]). One task: the gains (megabytes) stay in the worker that solved them."""
    row = row or cosim_row
    traj = belt_trajectory(config_path, name, weights)
    return [row(config_path, traj, name, label, i, fmu) for label, fmu in fmus]


def sweep_graph(config_path, names: list[str], plants: list, variants: list[dict], directory: str, row=None):
    """The sweep as dask.delayed tasks: one plant FMU per plant, shared by the tasks that use them, and one
    task per (trajectory, variant) (:func:`variant_rows`: its gains and its plants' rows); ``row`` (default
    :func:`cosim_row`, same arguments) makes each row. Each task's key is its function and a hash of its
    arguments: two sweeps on one scheduler share only the tasks that are the same."""
    from dask import delayed
    fmus = [(label, delayed(build_plant, pure=True)(config_path, what, factor, directory))
            for label, what, factor in plants]
    return [delayed(variant_rows, pure=True)(config_path, name, i, weights, fmus, row)
            for name in names for i, weights in enumerate(variants)]


def sweep(config_path, names, plants, variants, workers=None, scheduler=None, progress=False, row=None) -> dict:
    """{"rows", "wall_s", "workers"} of the sweep (the command's JSON); ``row``: :func:`sweep_graph`'s."""
    from ..description.config import load_config
    from ..planning.library import TrajectoryLibrary
    config = load_config(config_path)
    library = TrajectoryLibrary(config=config)
    for name in names:
        library.path(name)                               # refused here, with its reason, if not in the library
        if not library.path(name).is_file():
            raise BeltarmError(f"--trajectory: no trajectory {name!r} in {library.directory}")
    config_path = str(config.path)
    directory = tempfile.mkdtemp(prefix="beltarm-sweep-")
    t0 = time.perf_counter()
    try:
        groups, used = dask_tasks.compute(sweep_graph(config_path, names, plants, variants, directory, row),
                                          workers, scheduler, progress)
        rows = [r for group in groups for r in group]
    finally:
        shutil.rmtree(directory, ignore_errors=True)
    order = {label: i for i, (label, _, _) in enumerate(plants)}
    rows.sort(key=lambda r: (names.index(r["trajectory"]), order[r["plant"]], r["variant"]))
    return {"rows": rows, "wall_s": time.perf_counter() - t0, "workers": used}


def run(args) -> int:
    from .common import print_json
    names = [n.strip() for n in args.trajectory.split(",") if n.strip()]
    if not names:
        raise BeltarmError("--trajectory: name at least one trajectory")
    plants = parse_plants(args.plants)
    variants = parse_variants(args.variants)
    out = sweep(args.config, names, plants, variants, args.workers, args.scheduler, progress=not args.quiet)
    if args.json:
        print_json(out)
        return 0
    for r in out["rows"]:
        def f(key):
            v = r[key]
            return "    -" if v is None else f"{v:7.3f}"
        print(f"{r['trajectory']:<22} {r['plant']:<11} variant {r['variant']:3d}  rms {f('rms_mrad')}  final "
              f"{f('final_mrad')}  resid {f('residual_mrad')} mrad  max|zeta| {f('max_motor_torque_Nm')} Nm  "
              f"{r['goal_state']}{' (' + r['reason'] + ')' if r.get('reason') else ''}")
    print(f"{len(out['rows'])} runs in {out['wall_s']:.1f} s on {out['workers']} worker(s)")
    return 0
