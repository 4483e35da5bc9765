"""The Rust kinematics (services/core) against MuJoCo's own values on 100 random configurations:
site and body positions, mj_jacSite / mj_jacBody, subtree_com, mj_jacSubtreeCom, and the composite
inertia about the CoM recovered from MuJoCo's joint-space mass matrix (mj_fullM). Agreement 1e-9."""

import json
import subprocess

import mujoco
import numpy as np
from conftest import brace_env

from brace_sim import MODEL_PATH

SITES = ["left_foot", "right_foot", "left_hand", "right_hand", "left_shoulder", "right_shoulder", "imu", "lidar"]
BODIES = ["torso", "left_foot", "right_foot", "left_forearm", "right_forearm", "left_thigh"]
TOL = 1e-9


def random_configs(m: mujoco.MjModel, n: int, seed: int = 42) -> list[np.ndarray]:
    rng = np.random.default_rng(seed)
    out = []
    for _ in range(n):
        q = np.zeros(m.nq)
        q[0:3] = rng.uniform(-1, 1, 3)
        quat = rng.normal(size=4)
        q[3:7] = quat / np.linalg.norm(quat)
        for j in range(1, m.njnt):
            lo, hi = m.jnt_range[j]
            q[m.jnt_qposadr[j]] = rng.uniform(lo, hi)
        out.append(q)
    return out


def mujoco_composite_inertia(m: mujoco.MjModel, d: mujoco.MjData) -> np.ndarray:
    """I_G from MuJoCo's mass matrix: the free joint's rotational block is R^T I_O R about the base
    origin (base-frame angular dofs); shift it to the CoM with the parallel-axis theorem."""
    full = np.zeros((m.nv, m.nv))
    mujoco.mj_fullM(m, d, full)
    mass = full[0, 0]
    rot = d.xmat[1].reshape(3, 3)
    inertia_base_origin = rot @ full[3:6, 3:6] @ rot.T
    c = d.subtree_com[1] - d.xpos[1]
    return inertia_base_origin - mass * (np.dot(c, c) * np.eye(3) - np.outer(c, c))


def test_rust_kinematics_match_mujoco_on_100_random_configurations(brace_bin, tmp_path):
    m = mujoco.MjModel.from_xml_path(str(MODEL_PATH))
    d = mujoco.MjData(m)
    configs = random_configs(m, 100)
    inp = tmp_path / "configs.json"
    inp.write_text(json.dumps({"qpos": [q.tolist() for q in configs], "sites": SITES, "bodies": BODIES}))
    out = subprocess.run(
        [str(brace_bin), "kinematics", "--input", str(inp)], env=brace_env(), capture_output=True, text=True, check=True
    )
    rust = json.loads(out.stdout)
    assert abs(rust["total_mass_kg"] - float(m.body_subtreemass[1])) < TOL
    worst = 0.0
    jacp, jacr = np.zeros((3, m.nv)), np.zeros((3, m.nv))
    for q, r in zip(configs, rust["results"], strict=True):
        d.qpos[:] = q
        mujoco.mj_forward(m, d)

        def close(a, b, what):
            nonlocal worst
            err = float(np.max(np.abs(np.asarray(a) - np.asarray(b))))
            worst = max(worst, err)
            assert err < TOL, f"{what}: max error {err:g}"

        for s in SITES:
            sid = m.site(s).id
            mujoco.mj_jacSite(m, d, jacp, jacr, sid)
            close(r["sites"][s]["pos"], d.site_xpos[sid], f"site {s} position")
            close(r["sites"][s]["jacp"], jacp, f"site {s} jacp")
            close(r["sites"][s]["jacr"], jacr, f"site {s} jacr")
        for b in BODIES:
            bid = m.body(b).id
            mujoco.mj_jacBody(m, d, jacp, jacr, bid)
            close(r["bodies"][b]["pos"], d.xpos[bid], f"body {b} position")
            close(r["bodies"][b]["jacp"], jacp, f"body {b} jacp")
            close(r["bodies"][b]["jacr"], jacr, f"body {b} jacr")
        close(r["com"], d.subtree_com[1], "CoM (subtree_com)")
        mujoco.mj_jacSubtreeCom(m, d, jacp, 1)
        close(r["com_jacp"], jacp, "CoM Jacobian")
        close(r["inertia_about_com"], mujoco_composite_inertia(m, d), "composite inertia about the CoM")
    print(f"worst disagreement over 100 configurations: {worst:.3g}")
