#!/usr/bin/env python3
"""Does the shipped policy load, and act the same, under another (older) torch?

Run with the package's own interpreter: it computes the shipped policy's deterministic actions
(and critic values) on fixed inputs, runs the same computation under ``--python`` (an
interpreter with another torch, e.g. Python 3.8 with torch 2.4.1, the newest a Noetic robot may
have, or 1.13, the oldest the package supports), and compares the two. Prints both torch
versions, whether the metadata agree, the largest action and value difference and how many
values are bit-identical; exits 1 when the other interpreter cannot load the policy or a value
differs by more than ``--atol`` (float32 matrix products of different torch builds may differ
in the last bits, hence a tolerance rather than equality). Not part of CI: it needs a second
interpreter with numpy and PyYAML.

Usage: check_policy_old_torch.py --python <a Python 3.8 venv with torch 1.13 or 2.4>/bin/python [--policy policies/hybrid_ppo.pt] [--atol 1e-6]
(``--emit`` is the internal mode the other interpreter runs: it prints its results as JSON.)
"""
import argparse
import json
import os
import platform
import subprocess
import sys

ROOT = os.path.abspath(os.path.join(os.path.dirname(os.path.realpath(__file__)), ".."))
SRC = os.path.join(ROOT, "src")


def fixed_inputs(size):
    """The same float32 observations in every interpreter (numpy's legacy seeded generator)."""
    import numpy as np

    rng = np.random.RandomState(20250101)
    rows = [np.zeros((1, size)), np.full((1, size), 0.5), rng.uniform(-1.0, 1.0, (8, size)),
            rng.normal(0.0, 2.0, (16, size)), rng.uniform(-3.0, 3.0, (1, size))]
    return np.concatenate(rows).astype(np.float32)


def results(policy_path):
    """This interpreter's view of the policy: versions, metadata, actions and values."""
    sys.path.insert(0, SRC)
    import torch

    from dvrk_radioguide.control.policy_file import load_policy

    torch.set_num_threads(1)
    policy = load_policy(policy_path)
    x = torch.from_numpy(fixed_inputs(policy.obs_size))
    with torch.no_grad():
        actions = policy.act(x)
        values = policy.model.value(x)
        single = torch.cat([policy.act(x[i:i + 1]) for i in range(x.shape[0])])  # batch of one, the robot's
    meta = {k: policy.meta.get(k) for k in ("obs_size", "act_size", "code_version", "network", "observation")}
    return {"python": platform.python_version(), "torch": torch.__version__, "meta": meta,
            "actions": actions.double().tolist(), "values": values.double().tolist(),
            "actions_batch1": single.double().tolist(), "log_std": policy.model.log_std.detach().double().tolist()}


def _flat(x):
    return [v for row in x for v in row] if x and isinstance(x[0], list) else list(x)


def compare(mine, other, atol, print_fn=print):
    """Print the comparison; True when everything agrees within ``atol``."""
    print_fn("this interpreter:  python %s, torch %s" % (mine["python"], mine["torch"]))
    print_fn("other interpreter: python %s, torch %s" % (other["python"], other["torch"]))
    good = True
    if mine["meta"] != other["meta"]:
        print_fn("MISMATCH: the metadata differ: %r vs %r" % (mine["meta"], other["meta"]))
        good = False
    else:
        print_fn("metadata equal (obs_size %d, network %s)" % (mine["meta"]["obs_size"], mine["meta"]["network"]))
    for key, what in (("actions", "actions (batch of %d)"), ("actions_batch1", "actions (batch of one, row by row)"),
                      ("values", "critic values"), ("log_std", "log std")):
        a, b = _flat(mine[key]), _flat(other[key])
        if len(a) != len(b):
            print_fn("MISMATCH: %s: %d values here, %d there" % (key, len(a), len(b)))
            good = False
            continue
        diff = max(abs(x - y) for x, y in zip(a, b))
        same = sum(1 for x, y in zip(a, b) if x == y)
        ok = diff <= atol
        good = good and ok
        label = what % len(mine["actions"]) if "%d" in what else what
        print_fn("%-40s max |diff| %.3g, bit-identical %d of %d  %s" % (label + ":", diff, same, len(a),
                                                                      "ok" if ok else "MISMATCH (atol %g)" % atol))
    # within each interpreter, the batch-of-one path gives the batched actions to the bit
    for name, res in (("this", mine), ("other", other)):
        if _flat(res["actions"]) != _flat(res["actions_batch1"]):
            d = max(abs(x - y) for x, y in zip(_flat(res["actions"]), _flat(res["actions_batch1"])))
            print_fn("note: %s interpreter: batch-of-one actions differ from the batched ones by up to %.3g" % (name, d))
    return good


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--python", help="the other interpreter (with the other torch)")
    p.add_argument("--policy", default=os.path.join(ROOT, "policies", "hybrid_ppo.pt"))
    p.add_argument("--atol", type=float, default=1e-6)
    p.add_argument("--emit", action="store_true", help=argparse.SUPPRESS)
    args = p.parse_args(argv)
    policy = os.path.abspath(args.policy)
    if args.emit:
        print(json.dumps(results(policy)))
        return 0
    if not args.python:
        p.error("--python is required (the interpreter with the other torch)")
    mine = results(policy)
    env = dict(os.environ, PYTHONPATH=SRC)
    proc = subprocess.run([args.python, os.path.realpath(__file__), "--emit", "--policy", policy],
                          stdout=subprocess.PIPE, stderr=subprocess.PIPE, env=env, cwd=ROOT)
    if proc.returncode != 0:
        print("the other interpreter (%s) could not load the policy (exit %d):\n%s"
              % (args.python, proc.returncode, proc.stderr.decode(errors="replace")[-3000:]))
        return 1
    other = json.loads(proc.stdout.decode().strip().splitlines()[-1])
    good = compare(mine, other, args.atol)
    print("RESULT: %s" % ("the policy loads and acts the same" if good else "MISMATCH"))
    return 0 if good else 1


if __name__ == "__main__":
    sys.exit(main())
