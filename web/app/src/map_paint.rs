//! How the console's map panels keep up: which maps wait to be painted, and the
//! capture-to-paint latency and paint rate the page measures for itself.
//!
//! Maps arrive on `/ws/maps` faster or slower than the page paints; the page keeps only the
//! newest per sensor ([`PendingMaps`]) and paints them once per animation frame, so a burst of
//! messages never queues paints. The latency of a painted map is measured in the browser, not
//! on the server: the map's capture time is on the lab clock, the paint time on the page's
//! clock, and [`PaintStats`] relates the two by the smallest observed difference between a
//! message's send time (lab clock) and its arrival (page clock), i.e. it takes the fastest
//! delivery as taking no time. The figure is therefore capture-to-paint minus that fastest
//! delivery (on loopback a fraction of a millisecond), and every wait in the page's event
//! queue counts in it.

use std::collections::VecDeque;

/// Seconds of paints the statistics cover.
pub const STATS_WINDOW_S: f64 = 10.0;

/// The newest unpainted map of each sensor, with its arrival time on the page clock, ms.
#[derive(Debug)]
pub struct PendingMaps<M> {
    slots: [Option<(M, f64)>; 4],
    /// Maps replaced by a newer one before they were painted, per sensor.
    pub replaced: [u64; 4],
}

impl<M> Default for PendingMaps<M> {
    fn default() -> Self {
        Self {
            slots: [None, None, None, None],
            replaced: [0; 4],
        }
    }
}

impl<M> PendingMaps<M> {
    /// Keeps `map` as `sensor`'s newest (an unpainted older one is dropped and counted);
    /// sensors beyond the fourth are ignored.
    pub fn put(&mut self, sensor: usize, map: M, arrived_ms: f64) {
        let Some(slot) = self.slots.get_mut(sensor) else {
            return;
        };
        if slot.replace((map, arrived_ms)).is_some() {
            self.replaced[sensor] += 1;
        }
    }

    /// Takes every waiting map, in sensor order.
    pub fn take_all(&mut self) -> Vec<(usize, M, f64)> {
        self.slots
            .iter_mut()
            .enumerate()
            .filter_map(|(sensor, slot)| slot.take().map(|(map, at)| (sensor, map, at)))
            .collect()
    }
}

/// Latency percentiles of the paints in the window, ms.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct LatencySummary {
    /// Paints in the window.
    pub samples: usize,
    /// Median capture-to-paint latency, ms.
    pub p50_ms: f64,
    /// 99th percentile, ms.
    pub p99_ms: f64,
    /// Largest, ms.
    pub max_ms: f64,
}

/// Capture-to-paint latency and paint counts, measured in the page.
#[derive(Debug, Default)]
pub struct PaintStats {
    /// Smallest (arrival on the page clock - send time on the lab clock) seen, ms.
    offset_ms: Option<f64>,
    /// (paint time on the page clock, capture-to-paint latency, the server's part of it:
    /// capture to send) of recent paints, ms.
    recent: VecDeque<(f64, f64, f64)>,
    /// Maps painted since the page loaded, per sensor.
    pub painted: [u64; 4],
}

impl PaintStats {
    /// Notes a message's arrival: `sent_at_s` on the lab clock, `arrived_ms` on the page's.
    pub fn arrived(&mut self, sent_at_s: f64, arrived_ms: f64) {
        let offset = arrived_ms - sent_at_s * 1e3;
        if offset.is_finite() {
            self.offset_ms = Some(self.offset_ms.map_or(offset, |o| o.min(offset)));
        }
    }

    /// Notes that `sensor`'s map captured at `captured_at_s` and sent at `sent_at_s` (lab
    /// clock) was painted at `painted_ms` (page clock).
    pub fn painted(&mut self, sensor: usize, captured_at_s: f64, sent_at_s: f64, painted_ms: f64) {
        if let Some(count) = self.painted.get_mut(sensor) {
            *count += 1;
        }
        let Some(offset) = self.offset_ms else {
            return;
        };
        let latency_ms = painted_ms - offset - captured_at_s * 1e3;
        let server_ms = (sent_at_s - captured_at_s) * 1e3;
        if latency_ms.is_finite() {
            self.recent.push_back((painted_ms, latency_ms, server_ms));
        }
        while self
            .recent
            .front()
            .is_some_and(|&(at, _, _)| at < painted_ms - STATS_WINDOW_S * 1e3)
        {
            self.recent.pop_front();
        }
    }

    /// The `fraction` quantile (0..=1) of the latencies of the paints at or after
    /// `since_ms` (page clock), ms; `None` without such a paint.
    pub fn latency_quantile_since(&self, since_ms: f64, fraction: f64) -> Option<f64> {
        let mut latencies: Vec<f64> = self
            .recent
            .iter()
            .filter(|&&(at, _, _)| at >= since_ms)
            .map(|&(_, latency, _)| latency)
            .collect();
        latencies.sort_by(f64::total_cmp);
        quantile(&latencies, fraction)
    }

    /// Capture-to-paint latency over the paints of the last [`STATS_WINDOW_S`] s; `None`
    /// before any.
    pub fn latency(&self) -> Option<LatencySummary> {
        summarise(self.recent.iter().map(|&(_, latency, _)| latency).collect())
    }

    /// The server's part of it (capture to send, lab clock) over the same paints.
    pub fn server_latency(&self) -> Option<LatencySummary> {
        summarise(self.recent.iter().map(|&(_, _, server)| server).collect())
    }
}

/// Percentiles of `latencies`, ms; `None` when empty.
fn summarise(mut latencies: Vec<f64>) -> Option<LatencySummary> {
    if latencies.is_empty() {
        return None;
    }
    latencies.sort_by(f64::total_cmp);
    let at = |fraction: f64| quantile(&latencies, fraction).unwrap_or(f64::NAN);
    Some(LatencySummary {
        samples: latencies.len(),
        p50_ms: at(0.5),
        p99_ms: at(0.99),
        max_ms: at(1.0),
    })
}

/// The `fraction` quantile of sorted `values` (nearest rank); `None` when empty.
fn quantile(sorted: &[f64], fraction: f64) -> Option<f64> {
    let last = sorted.len().checked_sub(1)?;
    Some(sorted[((last as f64 * fraction.clamp(0.0, 1.0)).round() as usize).min(last)])
}

/// The slowest map rate the page asks for, Hz.
pub const MIN_MAP_RATE_HZ: f64 = 1.0;
/// A paint later than this behind its capture means the page is falling behind, ms.
const BEHIND_MS: f64 = 150.0;
/// A paint within this of its capture leaves room for more, ms.
const KEEPING_UP_MS: f64 = 50.0;
/// How much faster the page asks each time it keeps up: this factor, at least
/// [`STEP_HZ`] more (a page that keeps up reaches 40 Hz from its start at 20 in 2 s).
const GROWTH: f64 = 1.5;
/// Least increase each time the page keeps up, Hz.
const STEP_HZ: f64 = 2.0;
/// Updates to wait after slowing down before slowing down again: the maps already queued
/// in the socket still arrive late.
const HOLD_UPDATES: u32 = 1;

/// The map rate the page asks `/ws/maps` for, adapted to what it paints in time: half as
/// fast when the paints of the last period were late, half as fast again (up to the rate
/// wanted) when they were prompt. The caller gives a high quantile of the period's latencies,
/// not its last paint, so that one late paint does not halve the rate. A page that cannot decode and paint what it asked for would otherwise let the
/// messages queue in its socket for seconds.
#[derive(Debug, Clone, PartialEq)]
pub struct MapRate {
    wanted_hz: f64,
    /// The rate asked for now, Hz.
    pub rate_hz: f64,
    hold: u32,
}

impl MapRate {
    /// Starts at half the rate wanted and grows to it while the page keeps up: maps asked
    /// for faster than a loading page paints queue up before the first statistics.
    pub fn new(wanted_hz: f64) -> Self {
        Self {
            wanted_hz,
            rate_hz: (wanted_hz / 2.0).max(MIN_MAP_RATE_HZ).min(wanted_hz),
            hold: 0,
        }
    }

    /// The rate to open the stream with, Hz.
    pub fn initial_hz(&self) -> f64 {
        self.rate_hz
    }

    /// Called once a statistics period with the latency of its paints (ms; a high quantile,
    /// `None` without paints): the new rate to ask for, when it changes.
    pub fn update(&mut self, period_latency_ms: Option<f64>) -> Option<f64> {
        let latency_ms = period_latency_ms?;
        if self.hold > 0 {
            self.hold -= 1;
            return None;
        }
        let next = if latency_ms > BEHIND_MS {
            self.hold = HOLD_UPDATES;
            (self.rate_hz / 2.0).max(MIN_MAP_RATE_HZ)
        } else if latency_ms < KEEPING_UP_MS {
            (self.rate_hz * GROWTH)
                .max(self.rate_hz + STEP_HZ)
                .min(self.wanted_hz)
        } else {
            self.rate_hz
        };
        (next != self.rate_hz).then(|| {
            self.rate_hz = next;
            next
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn only_the_newest_map_of_a_sensor_waits() {
        let mut pending = PendingMaps::default();
        pending.put(1, "old", 1.0);
        pending.put(1, "new", 2.0);
        pending.put(3, "ring", 3.0);
        pending.put(7, "no such sensor", 4.0);
        assert_eq!(pending.replaced, [0, 1, 0, 0]);
        assert_eq!(pending.take_all(), vec![(1, "new", 2.0), (3, "ring", 3.0)]);
        assert!(pending.take_all().is_empty());
    }

    #[test]
    fn latency_is_paint_minus_capture_on_the_fastest_delivery_offset() {
        let mut stats = PaintStats::default();
        // The lab clock reads 100 s when the page clock reads 5000 ms; deliveries take 2 and
        // 0.5 ms: the offset is the faster one's, taken as no delivery time at all.
        stats.arrived(100.0, 100_002.0 - 95_000.0);
        stats.arrived(100.010, 100_010.5 - 95_000.0);
        // Captured at lab 100.000 s (page 5000 ms), painted at page 5020.5 ms: 20.5 ms, of
        // which the fastest delivery's 0.5 ms is not seen.
        stats.painted(2, 100.0, 100.004, 5020.5);
        let summary = stats.latency().expect("one paint");
        assert_eq!(summary.samples, 1);
        assert!((summary.p99_ms - 20.0).abs() < 1e-9, "{summary:?}");
        assert_eq!(stats.painted, [0, 0, 1, 0]);
        // The server's part: capture to send on the lab clock.
        let server = stats.server_latency().expect("one paint");
        assert!((server.p50_ms - 4.0).abs() < 1e-6, "{server:?}");
    }

    #[test]
    fn the_window_forgets_old_paints() {
        let mut stats = PaintStats::default();
        stats.arrived(0.0, 0.0);
        stats.painted(0, 0.0, 0.0, 100.0);
        stats.painted(0, 20.0, 20.0, 20_010.0);
        let summary = stats.latency().expect("paints");
        assert_eq!(summary.samples, 1);
        assert!((summary.max_ms - 10.0).abs() < 1e-9);
        assert_eq!(stats.painted[0], 2);
    }

    #[test]
    fn the_rate_follows_the_period_s_paints_not_the_whole_window() {
        let mut stats = PaintStats::default();
        stats.arrived(0.0, 0.0);
        for i in 0..10 {
            // Ten late paints, then ten prompt ones a second later.
            stats.painted(0, 0.0, 0.0, 200.0 + f64::from(i));
        }
        for i in 0..10 {
            stats.painted(1, 1.2, 1.2, 1210.0 + f64::from(i));
        }
        let period = stats.latency_quantile_since(1000.0, 0.9).expect("paints");
        assert!((period - 18.0).abs() < 1e-9, "{period}");
        assert!(stats.latency_quantile_since(5000.0, 0.9).is_none());
        assert!(stats.latency_quantile_since(0.0, 0.9).expect("paints") > 150.0);
    }

    #[test]
    fn percentiles_order_the_latencies() {
        let mut stats = PaintStats::default();
        stats.arrived(0.0, 0.0);
        for i in 0..100 {
            stats.painted(0, 0.0, 0.0, f64::from(i + 1));
        }
        let summary = stats.latency().expect("paints");
        assert_eq!(summary.samples, 100);
        assert!((summary.p50_ms - 51.0).abs() < 1e-9, "{summary:?}");
        assert!((summary.p99_ms - 99.0).abs() < 1e-9, "{summary:?}");
        assert!((summary.max_ms - 100.0).abs() < 1e-9);
    }

    #[test]
    fn a_page_behind_asks_for_less_and_one_keeping_up_for_more() {
        let mut rate = MapRate::new(20.0);
        assert_eq!(rate.initial_hz(), 10.0);
        assert_eq!(rate.update(None), None, "no paint yet");
        assert_eq!(rate.update(Some(20.0)), Some(15.0));
        assert_eq!(rate.update(Some(3000.0)), Some(7.5));
        // The maps queued before still arrive late: held once before halving again.
        assert_eq!(rate.update(Some(2500.0)), None);
        assert_eq!(rate.update(Some(1500.0)), Some(3.75));
        rate.update(Some(100.0));
        assert_eq!(
            rate.update(Some(100.0)),
            None,
            "between the bounds: no change"
        );
        // At least a step faster, and half as fast again once that is more.
        assert_eq!(rate.update(Some(10.0)), Some(5.75));
        assert_eq!(rate.update(Some(10.0)), Some(8.625));
        for _ in 0..4 {
            rate.update(Some(10.0));
        }
        assert_eq!(rate.rate_hz, 20.0, "up to the rate wanted, no further");
        let mut slow = MapRate::new(1.5);
        assert_eq!(slow.initial_hz(), MIN_MAP_RATE_HZ);
        assert_eq!(slow.update(Some(500.0)), None, "already at the slowest");
    }
}
