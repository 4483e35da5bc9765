//! The velocity command in force: the scenario's schedule (evaluated at each tick's simulated time,
//! so lockstep runs stay deterministic), replaced by the newest valid message on cmd/velocity once one
//! arrives. NaN or out-of-limit commands are refused, counted, and the last valid command stays.

use brace_core::msg::{ScheduledVelocity, VelocityCommand};

use crate::planner::Velocity;

pub struct CommandSource {
    schedule: Vec<ScheduledVelocity>,
    live: Option<Velocity>,
    /// Commands refused so far.
    pub rejected: u64,
}

impl CommandSource {
    pub fn new(schedule: Vec<ScheduledVelocity>) -> Self {
        CommandSource { schedule, live: None, rejected: 0 }
    }

    /// A new run's schedule (from sim/scene): it replaces the old one and any live command.
    pub fn set_schedule(&mut self, schedule: Vec<ScheduledVelocity>) {
        self.schedule = schedule;
        self.live = None;
    }

    pub fn at(&self, t_s: f64) -> Velocity {
        if let Some(v) = self.live {
            return v;
        }
        brace_core::scenario::command_at(&self.schedule, t_s)
    }

    /// Takes a live command if it is finite and within the scenario limits; else counts it.
    pub fn offer(&mut self, cmd: &VelocityCommand) -> Result<(), String> {
        let v = [cmd.vx_m_s, cmd.vy_m_s, cmd.wz_rad_s];
        if let Some((i, value, lim)) = brace_core::scenario::velocity_out_of_limits(v) {
            self.rejected += 1;
            let name = ["vx_m_s", "vy_m_s", "wz_rad_s"][i];
            return Err(format!("{name} = {value} is outside [-{lim}, {lim}]"));
        }
        self.live = Some(v);
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn schedule_then_live_commands_and_bad_ones_are_refused() {
        let schedule = vec![
            ScheduledVelocity { t_s: 0.0, command: Some(VelocityCommand { vx_m_s: 0.1, ..Default::default() }) },
            ScheduledVelocity { t_s: 2.0, command: Some(VelocityCommand { vx_m_s: 0.3, ..Default::default() }) },
        ];
        let mut c = CommandSource::new(schedule);
        assert_eq!(c.at(1.0)[0], 0.1);
        assert_eq!(c.at(2.5)[0], 0.3);
        assert!(c.offer(&VelocityCommand { vx_m_s: f64::NAN, ..Default::default() }).is_err());
        assert!(c.offer(&VelocityCommand { vy_m_s: 3.0, ..Default::default() }).is_err());
        assert_eq!(c.rejected, 2);
        assert_eq!(c.at(2.5)[0], 0.3, "the last valid command stays in force");
        c.offer(&VelocityCommand { vx_m_s: 0.2, wz_rad_s: 0.1, ..Default::default() }).unwrap();
        assert_eq!(c.at(0.0), [0.2, 0.0, 0.1]);
        c.set_schedule(vec![ScheduledVelocity {
            t_s: 0.0,
            command: Some(VelocityCommand { vy_m_s: 0.1, ..Default::default() }),
        }]);
        assert_eq!(c.at(5.0), [0.0, 0.1, 0.0], "a new run's schedule replaces the live command");
    }
}
