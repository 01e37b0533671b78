//! The plant's state for observers off its loop: [`PlantView`] and the wait-free queue it
//! goes through.

use crate::core::plant::PlantMode;

/// The plant's state and counters for observers off its loop (the HTTP endpoint,
/// `runtime::http`): `Copy`, pushed once per sample through a wait-free queue.
#[derive(Debug, Clone, Copy)]
pub struct PlantView {
    /// The core's counters.
    pub counters: crate::core::plant::PlantCounters,
    /// Samples produced (before faults).
    pub samples: u64,
    /// Datagrams sent (after faults).
    pub datagrams_sent: u64,
    /// Send errors.
    pub send_errors: u64,
    /// Samples sent later than their slot by more than one period.
    pub late_samples: u64,
    /// Plant time, s.
    pub plant_time_s: f64,
    /// True temperature, K.
    pub temperature_k: f64,
    /// True concentration, mol/cm³.
    pub c_mol_cm3: f64,
    /// The temperature last sent (with its noise), K.
    pub measured_temperature_k: f64,
    /// U in force, cal/(cm² s K).
    pub u_cal_cm2_s_k: f64,
    /// Why that U.
    pub mode: PlantMode,
    /// Sample sent → first command answering it received.
    pub round_trip: crate::runtime::stats::Buckets,
}

/// The plant loop's end of the observers' queue ([`publisher`]).
#[derive(Debug)]
pub struct PlantPublisher(rtrb::Producer<PlantView>);

/// The observers' end: the newest [`PlantView`] the plant pushed.
#[derive(Debug)]
pub struct PlantPublished(std::sync::Mutex<(rtrb::Consumer<PlantView>, Option<PlantView>)>);

impl PlantPublisher {
    /// Offer `view` to the observers; a full queue (no observer reading) skips it, never
    /// waits. (The plant's loop, once per sample; a test, with a view of its own.)
    pub fn publish(&mut self, view: PlantView) {
        let _ = self.0.push(view);
    }
}

/// A queue from the plant's loop to observers.
pub fn publisher() -> (PlantPublisher, PlantPublished) {
    // A few slots: an observer reads only the newest; a full queue skips a push, never waits.
    let (tx, rx) = rtrb::RingBuffer::new(8);
    (PlantPublisher(tx), PlantPublished(std::sync::Mutex::new((rx, None))))
}

impl PlantPublished {
    /// The newest view (None before the first sample).
    pub fn newest(&self) -> Option<PlantView> {
        let mut g = self.0.lock().unwrap_or_else(|e| e.into_inner());
        let (rx, newest) = &mut *g;
        while let Ok(v) = rx.pop() {
            *newest = Some(v);
        }
        *newest
    }
}
