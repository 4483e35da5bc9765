//! `brace kinematics --input FILE`: the Rust kinematics of given configurations, as JSON on stdout,
//! so sim/tests/test_kinematics_vs_mujoco.py can compare them with MuJoCo's own values.

use std::path::Path;

use anyhow::{Context, Result};
use brace_core::{Kinematics, RobotModel};
use nalgebra::DMatrix;
use serde::Deserialize;
use serde_json::{Map, Value, json};

#[derive(Deserialize)]
struct Input {
    qpos: Vec<Vec<f64>>,
    sites: Vec<String>,
    bodies: Vec<String>,
}

fn rows(m: &DMatrix<f64>) -> Value {
    Value::Array((0..m.nrows()).map(|r| json!(m.row(r).iter().copied().collect::<Vec<_>>())).collect())
}

pub fn run(model_path: &Path, input: &Path) -> Result<()> {
    let model = RobotModel::from_file(model_path)?;
    let text = std::fs::read_to_string(input).with_context(|| format!("read {}", input.display()))?;
    let input: Input = serde_json::from_str(&text).context("kinematics input JSON")?;
    let sites = input.sites.iter().map(|s| model.site_index(s)).collect::<Result<Vec<_>, _>>()?;
    let bodies = input.bodies.iter().map(|b| model.body_index(b)).collect::<Result<Vec<_>, _>>()?;
    let mut results = Vec::new();
    for (n, q) in input.qpos.iter().enumerate() {
        if q.len() != model.nq() {
            anyhow::bail!("qpos[{n}] has {} values, expected {}", q.len(), model.nq());
        }
        let kin = Kinematics::new(&model, q);
        let mut site_out = Map::new();
        for (name, &s) in input.sites.iter().zip(&sites) {
            let jac = kin.site_jacobian(&model, s);
            let p = kin.site_pos_world_m(&model, s);
            site_out.insert(
                name.clone(),
                json!({"pos": [p.x, p.y, p.z], "jacp": rows(&jac.jacp), "jacr": rows(&jac.jacr)}),
            );
        }
        let mut body_out = Map::new();
        for (name, &b) in input.bodies.iter().zip(&bodies) {
            let jac = kin.body_jacobian(&model, b);
            let p = kin.body_pos_world_m[b];
            body_out.insert(
                name.clone(),
                json!({"pos": [p.x, p.y, p.z], "jacp": rows(&jac.jacp), "jacr": rows(&jac.jacr)}),
            );
        }
        let com = kin.com_world_m(&model);
        let inertia = kin.composite_inertia_world_kg_m2(&model);
        results.push(json!({
            "sites": site_out,
            "bodies": body_out,
            "com": [com.x, com.y, com.z],
            "com_jacp": rows(&kin.com_jacobian(&model)),
            "inertia_about_com": rows(&DMatrix::from_iterator(3, 3, inertia.iter().copied())),
        }));
    }
    println!("{}", json!({"total_mass_kg": model.total_mass_kg(), "results": results}));
    Ok(())
}
