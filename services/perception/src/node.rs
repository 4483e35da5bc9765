//! The perception service's Zenoh node: sim/lidar and estimator/state in, perception/walls out. Each
//! scan is placed with the estimate of its own tick (held until that estimate arrives), so a lockstep
//! run gives the same walls every time. The callbacks only decode and queue; the fit runs on the
//! service's own task, off the threads that deliver the control loop's messages.

use std::collections::VecDeque;
use std::time::Instant;

use anyhow::Result;
use brace_core::keys::Keys;
use brace_core::msg::{BaseState, LidarScan};
use brace_core::node::{decode, stay_alive_until_shutdown, tick_of, tick_publisher};
use prost::Message;
use tokio::sync::{mpsc, watch};
use zenoh::Session;

use crate::WallFinder;

enum Input {
    Scan(LidarScan),
    Pose(Box<BaseState>),
}

/// Scans waiting for their tick's pose, and the recent poses.
#[derive(Default)]
pub struct Pairing {
    poses: VecDeque<(u64, BaseState)>,
    scans: VecDeque<LidarScan>,
}

const KEEP: usize = 16;

impl Pairing {
    /// A scan whose pose is here now, with that pose.
    fn ready(&mut self) -> Option<(LidarScan, BaseState)> {
        while let Some(scan) = self.scans.front() {
            let k = tick_of(scan.header);
            if let Some((_, pose)) = self.poses.iter().find(|(t, _)| *t == k) {
                let pose = pose.clone();
                return self.scans.pop_front().map(|s| (s, pose));
            }
            // Its pose is gone (older than what we keep) or a new run began: drop the scan.
            let newest = self.poses.back().map(|(t, _)| *t).unwrap_or(0);
            if newest > k + KEEP as u64 || newest < k.saturating_sub(1000) {
                self.scans.pop_front();
                continue;
            }
            return None;
        }
        None
    }

    fn offer_pose(&mut self, pose: BaseState) {
        let k = tick_of(pose.header);
        if self.poses.back().is_some_and(|(t, _)| k < *t) {
            self.poses.clear(); // a new run
        }
        self.poses.push_back((k, pose));
        while self.poses.len() > KEEP {
            self.poses.pop_front();
        }
    }

    fn offer_scan(&mut self, scan: LidarScan) {
        self.scans.push_back(scan);
        while self.scans.len() > 4 {
            self.scans.pop_front();
        }
    }
}

pub async fn run(
    session: Session,
    keys: Keys,
    config: brace_core::config::PerceptionConfig,
    shutdown: watch::Receiver<bool>,
) -> Result<()> {
    let finder = WallFinder::new(config);
    let publisher = tick_publisher(&session, &keys.perception_walls).await?;
    let (tx, mut rx) = mpsc::unbounded_channel::<Input>();
    let tx_scan = tx.clone();
    let scan_key = keys.sim_lidar.clone();
    let _scans = session
        .declare_subscriber(keys.sim_lidar.clone())
        .callback(move |sample| match decode::<LidarScan>(&sample) {
            Ok(s) => {
                let _ = tx_scan.send(Input::Scan(s));
            }
            Err(e) => tracing::warn!(key = %scan_key, "rejected scan: {e:#}"),
        })
        .await
        .map_err(|e| anyhow::anyhow!("subscribe {}: {e}", keys.sim_lidar))?;
    let _poses = session
        .declare_subscriber(keys.estimator_state.clone())
        .callback(move |sample| {
            if let Ok(p) = decode::<BaseState>(&sample) {
                let _ = tx.send(Input::Pose(Box::new(p)));
            }
        })
        .await
        .map_err(|e| anyhow::anyhow!("subscribe {}: {e}", keys.estimator_state))?;
    let worker = tokio::spawn(async move {
        let mut pairing = Pairing::default();
        let mut failures = 0u64;
        while let Some(input) = rx.recv().await {
            match input {
                Input::Scan(s) => pairing.offer_scan(s),
                Input::Pose(p) => pairing.offer_pose(*p),
            }
            while let Some((scan, pose)) = pairing.ready() {
                if let Some(delay) = brace_core::node::answer_delay() {
                    tokio::time::sleep(delay).await;
                }
                let t0 = Instant::now();
                match finder.walls(&scan, &pose) {
                    Ok(mut list) => {
                        list.compute_us = t0.elapsed().as_secs_f64() * 1e6;
                        if let Err(e) = publisher.put(list.encode_to_vec()).await {
                            tracing::error!("publish walls: {e}");
                        }
                    }
                    Err(e) => {
                        // An empty list still answers the scan (lockstep control waits for it).
                        failures += 1;
                        tracing::warn!(failures, "no walls from scan {}: {e}", tick_of(scan.header));
                        let list = brace_core::msg::WallList {
                            header: scan.header,
                            pose_tick: tick_of(pose.header),
                            ..Default::default()
                        };
                        if let Err(e) = publisher.put(list.encode_to_vec()).await {
                            tracing::error!("publish walls: {e}");
                        }
                    }
                }
            }
        }
    });
    let result = stay_alive_until_shutdown(&session, &keys, "perception", shutdown).await;
    worker.abort();
    result
}

#[cfg(test)]
mod tests {
    use super::*;
    use brace_core::msg::Header;

    fn scan(tick: u64) -> LidarScan {
        LidarScan { header: Some(Header { tick, sim_time_s: 0.0 }), ..Default::default() }
    }
    fn pose(tick: u64) -> BaseState {
        BaseState { header: Some(Header { tick, sim_time_s: 0.0 }), ..Default::default() }
    }

    #[test]
    fn a_scan_waits_for_its_ticks_pose_in_either_order() {
        let mut p = Pairing::default();
        p.offer_scan(scan(10));
        p.offer_pose(pose(9));
        assert!(p.ready().is_none(), "the scan of tick 10 waits for pose 10");
        p.offer_pose(pose(10));
        let (s, q) = p.ready().unwrap();
        assert_eq!((tick_of(s.header), tick_of(q.header)), (10, 10));
        p.offer_pose(pose(20));
        p.offer_scan(scan(20));
        assert_eq!(tick_of(p.ready().unwrap().1.header), 20, "the pose was there first");
        p.offer_scan(scan(21));
        for k in 22..60 {
            p.offer_pose(pose(k));
        }
        assert!(p.ready().is_none() && p.scans.is_empty(), "a scan whose pose never came is dropped");
    }
}
