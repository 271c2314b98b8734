//! The progress and checkpoint cadence of a training loop against a [`TrainingMonitor`].

use ope_core::{ControlFlow, ModelError, TrainingMonitor, TrainingProgress};

/// Whether step `step` (1-based, counted over all stages) falls on a cadence of `every` steps
/// (never with `every == 0`).
pub fn due(step: u64, every: u64) -> bool {
    every > 0 && step % every == 0
}

/// Books the losses of finished steps and reports their mean to the monitor.
#[derive(Debug, Clone, Default)]
pub struct ProgressLog {
    total_steps: u64,
    loss_sum: f64,
    loss_count: u64,
    last_train_loss: Option<f64>,
    examples: u64,
}

impl ProgressLog {
    /// A log for a run of `total_steps` steps over all stages.
    pub fn new(total_steps: u64) -> Self {
        ProgressLog { total_steps, ..Default::default() }
    }

    /// Books one finished step of `stage` that trained on `examples` rows with loss `loss`; a
    /// non-finite loss is an error, and a monitor that asks to stop
    /// ([`TrainingMonitor::should_stop`]) turns into [`ModelError::Cancelled`].
    pub fn record(
        &mut self,
        monitor: &mut dyn TrainingMonitor,
        stage: &str,
        step: u64,
        loss: f64,
        examples: usize,
    ) -> Result<(), ModelError> {
        if !loss.is_finite() {
            return Err(ModelError::Numeric(format!("the {stage} training loss is {loss} at step {step}")));
        }
        if monitor.should_stop() {
            return Err(ModelError::Cancelled);
        }
        self.loss_sum += loss;
        self.loss_count += 1;
        self.examples += examples as u64;
        Ok(())
    }

    /// Reports the mean training loss since the last report (and `validation_loss`) at `step`;
    /// a monitor that says stop turns into [`ModelError::Cancelled`].
    pub fn report(
        &mut self,
        monitor: &mut dyn TrainingMonitor,
        stage: &str,
        step: u64,
        validation_loss: Option<f64>,
    ) -> Result<(), ModelError> {
        if self.loss_count > 0 {
            self.last_train_loss = Some(self.loss_sum / self.loss_count as f64);
        }
        (self.loss_sum, self.loss_count) = (0.0, 0);
        let progress = TrainingProgress {
            stage: stage.to_string(),
            step,
            total_steps: self.total_steps,
            train_loss: self.last_train_loss.unwrap_or(f64::NAN),
            validation_loss,
        };
        match monitor.progress(&progress) {
            ControlFlow::Continue => Ok(()),
            ControlFlow::Stop => Err(ModelError::Cancelled),
        }
    }

    /// The mean training loss of the last report.
    pub fn last_train_loss(&self) -> Option<f64> {
        self.last_train_loss
    }

    /// Rows trained on so far in this run (a resumed run counts only its own steps).
    pub fn examples(&self) -> u64 {
        self.examples
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use ope_core::Checkpoint;

    struct StopAfter(usize, Vec<TrainingProgress>);
    impl TrainingMonitor for StopAfter {
        fn progress(&mut self, p: &TrainingProgress) -> ControlFlow {
            self.1.push(p.clone());
            if self.1.len() >= self.0 {
                ControlFlow::Stop
            } else {
                ControlFlow::Continue
            }
        }
        fn checkpoint(&mut self, _: Checkpoint) {}
    }

    #[test]
    fn reports_means_counts_examples_and_stops() {
        let mut log = ProgressLog::new(10);
        let mut monitor = StopAfter(2, Vec::new());
        log.record(&mut monitor, "s", 1, 1.0, 4).unwrap();
        log.record(&mut monitor, "s", 2, 3.0, 4).unwrap();
        log.report(&mut monitor, "s", 2, Some(0.5)).unwrap();
        assert_eq!((monitor.1[0].train_loss, monitor.1[0].total_steps, log.examples()), (2.0, 10, 8));
        // No step since the last report: the last mean is repeated, not zero.
        assert!(matches!(log.report(&mut monitor, "s", 2, None), Err(ModelError::Cancelled)));
        assert_eq!(monitor.1[1].train_loss, 2.0);
        assert!(log.record(&mut monitor, "s", 3, f64::NAN, 4).is_err());
        assert!(due(4, 2) && !due(3, 2) && !due(4, 0));
    }

    /// Stops when its flag is set, without any progress report in between.
    struct Flag(bool);
    impl TrainingMonitor for Flag {
        fn progress(&mut self, _: &TrainingProgress) -> ControlFlow {
            ControlFlow::Continue
        }
        fn checkpoint(&mut self, _: Checkpoint) {}
        fn should_stop(&mut self) -> bool {
            self.0
        }
    }

    #[test]
    fn a_stop_is_heard_at_the_next_step_not_the_next_report() {
        let mut log = ProgressLog::new(1_000_000);
        let mut monitor = Flag(false);
        log.record(&mut monitor, "s", 1, 1.0, 4).unwrap();
        monitor.0 = true;
        assert!(matches!(log.record(&mut monitor, "s", 2, 1.0, 4), Err(ModelError::Cancelled)));
    }
}
