//! The robot model, read from the same MJCF file the simulator loads (`sim/models/brace_humanoid.xml`).
//!
//! Only the subset of MJCF that the brace model uses is accepted, and anything outside it is refused
//! with the element and attribute named, so the kinematics can never silently disagree with MuJoCo:
//! bodies with `pos` and no rotation, an explicit `<inertial pos mass diaginertia>` on every body, one
//! `<freejoint>` on the root body and hinge joints with explicit `axis` and `range` at the body origin.

use std::path::{Path, PathBuf};

use nalgebra::{Matrix3, Vector3};
use thiserror::Error;

#[derive(Debug, Error)]
pub enum ModelError {
    #[error("cannot read model file {path}: {source}")]
    Io { path: PathBuf, source: std::io::Error },
    #[error("model XML is not well formed: {0}")]
    Xml(#[from] roxmltree::Error),
    #[error("model element <{element}> (name {name:?}): {message}")]
    Unsupported { element: String, name: String, message: String },
    #[error("model references unknown {kind} {name:?}")]
    UnknownName { kind: &'static str, name: String },
}

/// A rigid body of the kinematic tree. Body 0 is the root (the torso, floating base).
#[derive(Debug, Clone)]
pub struct Body {
    pub name: String,
    /// Index of the parent body; `None` for the root.
    pub parent: Option<usize>,
    /// Body origin in the parent's frame, m.
    pub pos_in_parent_m: Vector3<f64>,
    pub mass_kg: f64,
    /// Centre of mass in the body frame, m.
    pub com_in_body_m: Vector3<f64>,
    /// Rotational inertia about the body's centre of mass, body frame, kg m^2.
    pub inertia_body_kg_m2: Matrix3<f64>,
    /// The hinge joint that moves this body relative to its parent, if any (index into `joints`).
    pub joint: Option<usize>,
}

/// An actuated hinge joint.
#[derive(Debug, Clone)]
pub struct Joint {
    pub name: String,
    /// Body moved by the joint.
    pub body: usize,
    /// Unit rotation axis in the body frame (which equals the parent frame at zero angle).
    pub axis: Vector3<f64>,
    pub range_rad: [f64; 2],
    /// Symmetric torque limit of the joint's motor, N m.
    pub torque_limit_nm: f64,
    /// Index in MuJoCo's qpos (7 + joint index) and qvel (6 + joint index).
    pub qpos_index: usize,
    pub dof_index: usize,
}

/// A named point on a body (feet, hands, shoulders, IMU, LiDAR).
#[derive(Debug, Clone)]
pub struct Site {
    pub name: String,
    pub body: usize,
    pub pos_in_body_m: Vector3<f64>,
}

/// A named sphere geom (the feet's toe and heel, the hands): where the robot touches the world.
#[derive(Debug, Clone)]
pub struct ContactSphere {
    pub name: String,
    pub body: usize,
    pub center_in_body_m: Vector3<f64>,
    pub radius_m: f64,
}

/// A named pose of the model (MJCF `<key>`), full qpos.
#[derive(Debug, Clone)]
pub struct Keyframe {
    pub name: String,
    pub qpos: Vec<f64>,
}

#[derive(Debug, Clone)]
pub struct RobotModel {
    pub name: String,
    pub bodies: Vec<Body>,
    /// Actuated joints in MJCF (= qpos and actuator) order.
    pub joints: Vec<Joint>,
    pub sites: Vec<Site>,
    /// Named sphere geoms; other geoms are the simulator's business.
    pub contact_spheres: Vec<ContactSphere>,
    pub keyframes: Vec<Keyframe>,
    pub gravity_m_s2: Vector3<f64>,
    pub timestep_s: f64,
}

impl RobotModel {
    /// Number of qpos entries: 7 for the free joint (position, quaternion w x y z), then one per joint.
    pub fn nq(&self) -> usize {
        7 + self.joints.len()
    }
    /// Number of velocity degrees of freedom: 6 (world linear, body angular) + one per joint.
    pub fn nv(&self) -> usize {
        6 + self.joints.len()
    }
    pub fn total_mass_kg(&self) -> f64 {
        self.bodies.iter().map(|b| b.mass_kg).sum()
    }
    pub fn site_index(&self, name: &str) -> Result<usize, ModelError> {
        self.sites
            .iter()
            .position(|s| s.name == name)
            .ok_or_else(|| ModelError::UnknownName { kind: "site", name: name.into() })
    }
    pub fn contact_sphere_index(&self, name: &str) -> Result<usize, ModelError> {
        self.contact_spheres
            .iter()
            .position(|s| s.name == name)
            .ok_or_else(|| ModelError::UnknownName { kind: "sphere geom", name: name.into() })
    }
    pub fn body_index(&self, name: &str) -> Result<usize, ModelError> {
        self.bodies
            .iter()
            .position(|b| b.name == name)
            .ok_or_else(|| ModelError::UnknownName { kind: "body", name: name.into() })
    }
    pub fn joint_index(&self, name: &str) -> Result<usize, ModelError> {
        self.joints
            .iter()
            .position(|j| j.name == name)
            .ok_or_else(|| ModelError::UnknownName { kind: "joint", name: name.into() })
    }
    pub fn keyframe(&self, name: &str) -> Result<&Keyframe, ModelError> {
        self.keyframes
            .iter()
            .find(|k| k.name == name)
            .ok_or_else(|| ModelError::UnknownName { kind: "keyframe", name: name.into() })
    }
    /// True if `ancestor` is `body` or lies on its path to the root.
    pub fn is_ancestor_or_self(&self, ancestor: usize, body: usize) -> bool {
        let mut b = Some(body);
        while let Some(i) = b {
            if i == ancestor {
                return true;
            }
            b = self.bodies[i].parent;
        }
        false
    }

    pub fn from_file(path: impl AsRef<Path>) -> Result<Self, ModelError> {
        let path = path.as_ref();
        let text = std::fs::read_to_string(path).map_err(|source| ModelError::Io { path: path.to_owned(), source })?;
        Self::from_mjcf_str(&text)
    }

    pub fn from_mjcf_str(text: &str) -> Result<Self, ModelError> {
        let doc = roxmltree::Document::parse(text)?;
        let root = doc.root_element();
        let mut model = RobotModel {
            name: root.attribute("model").unwrap_or("robot").to_string(),
            bodies: Vec::new(),
            joints: Vec::new(),
            sites: Vec::new(),
            contact_spheres: Vec::new(),
            keyframes: Vec::new(),
            gravity_m_s2: Vector3::new(0.0, 0.0, -9.81),
            timestep_s: 0.002,
        };
        for child in root.children().filter(|n| n.is_element()) {
            match child.tag_name().name() {
                "compiler" if child.attribute("angle") != Some("radian") => {
                    return Err(unsupported(child, "compiler angle must be \"radian\""));
                }
                "option" => {
                    if let Some(g) = child.attribute("gravity") {
                        model.gravity_m_s2 = vec3(child, "gravity", g)?;
                    }
                    if let Some(t) = child.attribute("timestep") {
                        model.timestep_s = number(child, "timestep", t)?;
                    }
                }
                "worldbody" => {
                    let bodies: Vec<_> = child.children().filter(|n| n.has_tag_name("body")).collect();
                    if bodies.len() != 1 {
                        return Err(unsupported(child, "worldbody must hold exactly one body (the robot)"));
                    }
                    parse_body(&mut model, bodies[0], None)?;
                }
                "actuator" => {
                    for motor in child.children().filter(|n| n.is_element()) {
                        if !motor.has_tag_name("motor") {
                            return Err(unsupported(motor, "only <motor> actuators are supported"));
                        }
                        let joint_name = required(motor, "joint")?;
                        let j = model.joint_index(joint_name)?;
                        let range = vec_n(motor, "ctrlrange", required(motor, "ctrlrange")?, 2)?;
                        if (range[0] + range[1]).abs() > 1e-12 || range[1] <= 0.0 {
                            return Err(unsupported(motor, "ctrlrange must be symmetric, -L L"));
                        }
                        model.joints[j].torque_limit_nm = range[1];
                    }
                }
                "keyframe" => {
                    for key in child.children().filter(|n| n.has_tag_name("key")) {
                        let name = key.attribute("name").unwrap_or("").to_string();
                        let qpos = numbers(key, "qpos", required(key, "qpos")?)?;
                        model.keyframes.push(Keyframe { name, qpos });
                    }
                }
                _ => {}
            }
        }
        for (i, j) in model.joints.iter().enumerate() {
            if j.torque_limit_nm <= 0.0 {
                return Err(ModelError::Unsupported {
                    element: "joint".into(),
                    name: j.name.clone(),
                    message: format!("joint {i} has no <motor>: every hinge must be actuated"),
                });
            }
        }
        for k in &model.keyframes {
            if k.qpos.len() != model.nq() {
                return Err(ModelError::Unsupported {
                    element: "key".into(),
                    name: k.name.clone(),
                    message: format!("qpos has {} values, the model has nq = {}", k.qpos.len(), model.nq()),
                });
            }
        }
        Ok(model)
    }
}

fn parse_body(model: &mut RobotModel, node: roxmltree::Node, parent: Option<usize>) -> Result<(), ModelError> {
    let name = required(node, "name")?.to_string();
    for attr in ["quat", "euler", "axisangle", "xyaxes", "zaxis", "childclass"] {
        if node.attribute(attr).is_some() {
            return Err(unsupported(node, &format!("attribute {attr} is not supported (bodies carry pos only)")));
        }
    }
    let pos = match node.attribute("pos") {
        Some(p) => vec3(node, "pos", p)?,
        None => Vector3::zeros(),
    };
    let index = model.bodies.len();
    model.bodies.push(Body {
        name,
        parent,
        pos_in_parent_m: pos,
        mass_kg: 0.0,
        com_in_body_m: Vector3::zeros(),
        inertia_body_kg_m2: Matrix3::zeros(),
        joint: None,
    });
    let mut has_inertial = false;
    for child in node.children().filter(|n| n.is_element()) {
        match child.tag_name().name() {
            "freejoint" if parent.is_some() => {
                return Err(unsupported(child, "a freejoint is only allowed on the root body"));
            }
            "joint" => {
                if parent.is_none() {
                    return Err(unsupported(child, "the root body takes a freejoint, not a joint"));
                }
                if model.bodies[index].joint.is_some() {
                    return Err(unsupported(child, "at most one joint per body"));
                }
                if child.attribute("type").is_some_and(|t| t != "hinge") {
                    return Err(unsupported(child, "only hinge joints are supported"));
                }
                if child.attribute("pos").is_some() {
                    return Err(unsupported(child, "joints must sit at the body origin (no pos)"));
                }
                let axis = vec3(child, "axis", required(child, "axis")?)?;
                let norm = axis.norm();
                if norm < 1e-9 {
                    return Err(unsupported(child, "axis has zero length"));
                }
                let range = vec_n(child, "range", required(child, "range")?, 2)?;
                let j = model.joints.len();
                model.joints.push(Joint {
                    name: required(child, "name")?.to_string(),
                    body: index,
                    axis: axis / norm,
                    range_rad: [range[0], range[1]],
                    torque_limit_nm: 0.0,
                    qpos_index: 7 + j,
                    dof_index: 6 + j,
                });
                model.bodies[index].joint = Some(j);
            }
            "inertial" => {
                for attr in ["quat", "euler", "fullinertia", "axisangle"] {
                    if child.attribute(attr).is_some() {
                        return Err(unsupported(child, &format!("inertial attribute {attr} is not supported")));
                    }
                }
                let b = &mut model.bodies[index];
                b.com_in_body_m = vec3(child, "pos", required(child, "pos")?)?;
                b.mass_kg = number(child, "mass", required(child, "mass")?)?;
                let d = vec3(child, "diaginertia", required(child, "diaginertia")?)?;
                b.inertia_body_kg_m2 = Matrix3::from_diagonal(&d);
                has_inertial = true;
            }
            "site" => {
                let pos = match child.attribute("pos") {
                    Some(p) => vec3(child, "pos", p)?,
                    None => Vector3::zeros(),
                };
                if child.attribute("quat").is_some() || child.attribute("euler").is_some() {
                    return Err(unsupported(child, "sites carry pos only"));
                }
                model.sites.push(Site { name: required(child, "name")?.to_string(), body: index, pos_in_body_m: pos });
            }
            "geom" if child.attribute("type") == Some("sphere") && child.attribute("name").is_some() => {
                let center = match child.attribute("pos") {
                    Some(p) => vec3(child, "pos", p)?,
                    None => Vector3::zeros(),
                };
                let radius_m = vec_n(child, "size", required(child, "size")?, 1)?[0];
                model.contact_spheres.push(ContactSphere {
                    name: required(child, "name")?.to_string(),
                    body: index,
                    center_in_body_m: center,
                    radius_m,
                });
            }
            "body" => parse_body(model, child, Some(index))?,
            _ => {}
        }
    }
    if !has_inertial {
        return Err(unsupported(node, "every body needs an explicit <inertial>"));
    }
    Ok(())
}

fn unsupported(node: roxmltree::Node, message: &str) -> ModelError {
    ModelError::Unsupported {
        element: node.tag_name().name().to_string(),
        name: node.attribute("name").unwrap_or("").to_string(),
        message: message.to_string(),
    }
}

fn required<'a>(node: roxmltree::Node<'a, 'a>, attr: &str) -> Result<&'a str, ModelError> {
    node.attribute(attr).ok_or_else(|| unsupported(node, &format!("missing attribute {attr}")))
}

fn numbers(node: roxmltree::Node, attr: &str, text: &str) -> Result<Vec<f64>, ModelError> {
    text.split_whitespace()
        .map(|t| t.parse::<f64>().map_err(|_| unsupported(node, &format!("{attr}: {t:?} is not a number"))))
        .collect()
}

fn number(node: roxmltree::Node, attr: &str, text: &str) -> Result<f64, ModelError> {
    Ok(vec_n(node, attr, text, 1)?[0])
}

fn vec_n(node: roxmltree::Node, attr: &str, text: &str, n: usize) -> Result<Vec<f64>, ModelError> {
    let v = numbers(node, attr, text)?;
    if v.len() != n {
        return Err(unsupported(node, &format!("{attr} needs {n} numbers, got {}", v.len())));
    }
    Ok(v)
}

fn vec3(node: roxmltree::Node, attr: &str, text: &str) -> Result<Vector3<f64>, ModelError> {
    let v = vec_n(node, attr, text, 3)?;
    Ok(Vector3::new(v[0], v[1], v[2]))
}

/// Path of the shipped robot model, relative to the repository root.
pub const DEFAULT_MODEL_PATH: &str = "sim/models/brace_humanoid.xml";

#[cfg(test)]
mod tests {
    use super::*;

    fn shipped() -> RobotModel {
        RobotModel::from_file(concat!(env!("CARGO_MANIFEST_DIR"), "/../../sim/models/brace_humanoid.xml")).unwrap()
    }

    #[test]
    fn shipped_model_has_the_papers_layout() {
        let m = shipped();
        assert_eq!(m.joints.len(), 18);
        assert!((m.total_mass_kg() - 20.0).abs() <= 0.5);
        assert_eq!(m.nq(), 25);
        assert_eq!(m.nv(), 24);
        assert_eq!(m.joints[0].name, "left_hip_yaw");
        assert_eq!(m.joints[4].name, "left_ankle");
        assert_eq!(m.joints[17].name, "right_elbow");
        assert!(m.site_index("left_foot").is_ok());
        assert!(m.keyframe("nominal").is_ok());
        // Toe and heel: 10.8 cm apart, 2 cm spheres, on the foot body; the sole site level with their bottoms.
        let toe = &m.contact_spheres[m.contact_sphere_index("left_toe_geom").unwrap()];
        let heel = &m.contact_spheres[m.contact_sphere_index("left_heel_geom").unwrap()];
        assert_eq!(toe.body, m.body_index("left_foot").unwrap());
        assert!((toe.center_in_body_m.x - heel.center_in_body_m.x - 0.108).abs() < 1e-12);
        assert_eq!(toe.radius_m, 0.02);
        let sole = &m.sites[m.site_index("left_foot").unwrap()];
        assert!((sole.pos_in_body_m.z - (toe.center_in_body_m.z - toe.radius_m)).abs() < 1e-12);
    }

    #[test]
    fn unsupported_features_are_refused_with_the_element_named() {
        let xml = r#"<mujoco><compiler angle="radian"/><worldbody><body name="a" quat="1 0 0 0">
            <inertial pos="0 0 0" mass="1" diaginertia="1 1 1"/></body></worldbody></mujoco>"#;
        let err = RobotModel::from_mjcf_str(xml).unwrap_err().to_string();
        assert!(err.contains("quat") && err.contains("\"a\""), "{err}");
        let xml = r#"<mujoco><compiler angle="radian"/><worldbody><body name="a">
            <freejoint/><inertial pos="0 0 0" mass="1" diaginertia="1 1 1"/>
            <body name="b"><joint name="j" axis="0 1 0" range="-1 1"/></body></body></worldbody></mujoco>"#;
        let err = RobotModel::from_mjcf_str(xml).unwrap_err().to_string();
        assert!(err.contains("inertial") && err.contains("\"b\""), "{err}");
    }
}
