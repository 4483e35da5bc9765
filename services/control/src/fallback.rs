//! Real time: control answers every tick, even when an input it should have stops coming (the
//! MPC's answer, perception's walls). Each such input is tracked here: it is lost once the newest
//! one held is older than its limit (with none yet, once the run, or the controller that reads it,
//! has gone that long without one). Control then answers without it (the HLIP stance law without
//! the MPC; no wall in reach without perception, so no hand is raised), counts the episode and its
//! ticks, and takes the input up again with its first fresh message. Lockstep never falls back: it
//! waits for each input, which keeps a run deterministic.

/// What one tick changed about an input.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(crate) enum Change {
    None,
    /// Lost at this tick.
    Lost,
    /// Fresh again at this tick, after this many ticks without it.
    Back(u64),
}

/// One input's fallback state and counts, this run.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub(crate) struct Fallback {
    /// The input is lost now.
    pub lost: bool,
    /// Times it was lost this run.
    pub episodes: u64,
    /// Ticks answered without it this run.
    pub ticks: u64,
    /// Ticks of the episode under way.
    episode_ticks: u64,
    /// The tick from which the input is expected: the run's first tick, or the first tick of the
    /// controller that reads it.
    since: Option<u64>,
    last_tick: Option<u64>,
}

impl Fallback {
    /// Tick `tick` is answered, and the newest input held is of tick `newest` (None: none this run):
    /// lost when it, or the tick from which one is expected, is `max_age_ticks` or more behind.
    pub(crate) fn observe(&mut self, tick: u64, newest: Option<u64>, max_age_ticks: u64) -> Change {
        if self.last_tick.is_some_and(|t| tick < t) {
            *self = Fallback::default(); // a new run
        }
        self.last_tick = Some(tick);
        let since = *self.since.get_or_insert(tick);
        let reference = newest.map_or(since, |t| t.max(since));
        let lost = tick.saturating_sub(reference) >= max_age_ticks;
        let change = match (self.lost, lost) {
            (false, true) => {
                self.episodes += 1;
                self.episode_ticks = 0;
                Change::Lost
            }
            (true, false) => Change::Back(self.episode_ticks),
            _ => Change::None,
        };
        if lost {
            self.ticks += 1;
            self.episode_ticks += 1;
        }
        self.lost = lost;
        change
    }

    /// The controller in force does not read the input: nothing is expected until one that does
    /// takes over (from its first tick), and nothing is lost meanwhile. The run's counts are kept.
    pub(crate) fn not_read(&mut self) {
        self.since = None;
        self.lost = false;
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn an_input_is_lost_at_its_age_limit_counted_per_episode_and_taken_up_again() {
        let mut f = Fallback::default();
        // Answers at ticks 0, 2, 4 (every 2), then none from tick 6 on: with a limit of 6 ticks the
        // input is lost at tick 10, six ticks after the last answer.
        let newest = |tick: u64| Some(tick.min(4) / 2 * 2);
        for tick in 0..10 {
            assert_eq!(f.observe(tick, newest(tick), 6), Change::None, "tick {tick}");
        }
        assert_eq!(f.observe(10, newest(10), 6), Change::Lost);
        for tick in 11..20 {
            assert_eq!(f.observe(tick, newest(tick), 6), Change::None);
        }
        assert!(f.lost && f.episodes == 1 && f.ticks == 10, "{f:?}");
        assert_eq!(f.observe(20, Some(20), 6), Change::Back(10), "a fresh answer ends the episode");
        assert!(!f.lost && f.ticks == 10);
        assert_eq!(f.observe(26, Some(20), 6), Change::Lost, "lost again: a second episode");
        assert_eq!((f.episodes, f.ticks), (2, 11));
    }

    #[test]
    fn none_yet_counts_from_the_run_or_the_controller_switch_and_a_new_run_starts_afresh() {
        let mut f = Fallback::default();
        assert_eq!(f.observe(0, None, 6), Change::None, "the run's first tick: none expected yet");
        assert_eq!(f.observe(5, None, 6), Change::None);
        assert_eq!(f.observe(6, None, 6), Change::Lost, "six ticks into the run with none");
        // A new run (the tick goes back): counts start at zero.
        assert_eq!(f.observe(0, None, 6), Change::None);
        assert_eq!((f.episodes, f.ticks, f.lost), (0, 0, false));
        // Another controller from tick 1 to 199: nothing expected; back at 200, an old answer
        // (tick 90) does not count against the new controller's first ticks.
        f.not_read();
        assert_eq!(f.observe(200, Some(90), 6), Change::None);
        assert_eq!(f.observe(205, Some(90), 6), Change::None);
        assert_eq!(f.observe(206, Some(90), 6), Change::Lost);
    }
}
