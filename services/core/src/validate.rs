//! Checks on messages that arrive from the network. A failed check names the field and the limit.

use thiserror::Error;

use crate::msg::JointCommand;

#[derive(Debug, Error, PartialEq)]
pub enum InvalidMessage {
    #[error("{field}: expected {expected} values, got {got}")]
    WrongLength { field: &'static str, expected: usize, got: usize },
    #[error("{field}[{index}] is not finite ({value})")]
    NotFinite { field: &'static str, index: usize, value: f64 },
    #[error("{field}[{index}] = {value} is negative")]
    Negative { field: &'static str, index: usize, value: f64 },
}

/// A joint command must carry exactly `joints` finite values in every field, and non-negative gains.
pub fn joint_command(cmd: &JointCommand, joints: usize) -> Result<(), InvalidMessage> {
    let fields: [(&'static str, &[f64], bool); 5] = [
        ("q_des_rad", &cmd.q_des_rad, false),
        ("qd_des_rad_s", &cmd.qd_des_rad_s, false),
        ("kp_nm_per_rad", &cmd.kp_nm_per_rad, true),
        ("kd_nm_s_per_rad", &cmd.kd_nm_s_per_rad, true),
        ("tau_ff_nm", &cmd.tau_ff_nm, false),
    ];
    for (field, values, gain) in fields {
        if values.len() != joints {
            return Err(InvalidMessage::WrongLength { field, expected: joints, got: values.len() });
        }
        for (index, &value) in values.iter().enumerate() {
            if !value.is_finite() {
                return Err(InvalidMessage::NotFinite { field, index, value });
            }
            if gain && value < 0.0 {
                return Err(InvalidMessage::Negative { field, index, value });
            }
        }
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    fn ok(n: usize) -> JointCommand {
        JointCommand {
            q_des_rad: vec![0.0; n],
            qd_des_rad_s: vec![0.0; n],
            kp_nm_per_rad: vec![1.0; n],
            kd_nm_s_per_rad: vec![0.1; n],
            tau_ff_nm: vec![0.0; n],
            ..Default::default()
        }
    }

    #[test]
    fn rejects_wrong_sizes_nan_and_negative_gains() {
        assert!(joint_command(&ok(18), 18).is_ok());
        assert_eq!(
            joint_command(&ok(17), 18),
            Err(InvalidMessage::WrongLength { field: "q_des_rad", expected: 18, got: 17 })
        );
        let mut c = ok(18);
        c.tau_ff_nm[3] = f64::NAN;
        assert!(matches!(joint_command(&c, 18), Err(InvalidMessage::NotFinite { field: "tau_ff_nm", index: 3, .. })));
        let mut c = ok(18);
        c.kd_nm_s_per_rad[0] = -1.0;
        assert!(matches!(joint_command(&c, 18), Err(InvalidMessage::Negative { field: "kd_nm_s_per_rad", .. })));
    }
}
