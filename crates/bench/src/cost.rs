//! What training and evaluation cost, from what the service and the model's metrics report.

use ope_client::Trained;
use ope_proto::v1 as pb;
use serde_json::Value;

use crate::{BenchError, EvaluationCost, TrainingCost};

/// A stored JSON text (config, metrics), `null` where it does not parse.
pub(crate) fn parse_json(text: &str) -> Value {
    serde_json::from_str(text).unwrap_or(Value::Null)
}

/// The cost of a finished training job that took `wall_s` from creation to its final event.
/// Every trainer reports `training_examples` (the examples it trained on in the attempt that
/// finished, summed over stages; for an ensemble, over members) at the top of its metrics.
pub(crate) fn training_cost(trained: &Trained, wall_s: f64) -> Result<TrainingCost, BenchError> {
    let config = parse_json(&trained.job.config_json);
    let metrics = parse_json(&trained.model.metrics_json);
    let examples = metrics.get("training_examples").and_then(Value::as_u64).ok_or_else(|| BenchError::Metrics {
        model: trained.model.id,
        message: "the metrics report no `training_examples` (a whole number)".into(),
    })? as f64;
    let reported_wall_s = metrics.get("wall_time_s").and_then(Value::as_f64);
    let examples_per_s = metrics.get("examples_per_second").and_then(Value::as_f64).unwrap_or(examples / wall_s);
    Ok(TrainingCost { wall_s, reported_wall_s, examples, examples_per_s, config, metrics })
}

impl EvaluationCost {
    /// Adds one evaluation that took `wall_s` at the client.
    pub(crate) fn add(&mut self, e: &pb::ValueEstimate, wall_s: f64) {
        self.wall_s += wall_s;
        self.server_wall_s += e.wall_time_seconds;
        self.transitions += e.rollouts as f64 * e.mean_episode_length;
        self.transitions_per_s = if self.server_wall_s > 0.0 { self.transitions / self.server_wall_s } else { 0.0 };
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn trained(metrics: Value) -> Trained {
        Trained {
            job: pb::Job { config_json: r#"{"ensemble_size": 2}"#.into(), ..Default::default() },
            model: pb::Model { id: 7, metrics_json: metrics.to_string(), ..Default::default() },
        }
    }

    #[test]
    fn training_examples_come_from_the_metrics() {
        let cost =
            training_cost(&trained(serde_json::json!({"training_examples": 256000, "wall_time_s": 2.0})), 4.0).unwrap();
        assert_eq!((cost.examples, cost.reported_wall_s), (256000.0, Some(2.0)));
        assert_eq!(cost.examples_per_s, 64000.0, "over the client's wall time when the metrics give no rate");
        assert_eq!(cost.config["ensemble_size"], 2);
        let reported = serde_json::json!({"training_examples": 10, "examples_per_second": 5.0});
        assert_eq!(training_cost(&trained(reported), 1.0).unwrap().examples_per_s, 5.0);
    }

    #[test]
    fn missing_training_examples_are_an_error() {
        let err = training_cost(&trained(serde_json::json!({"members": [{"training_examples": 5}]})), 1.0).unwrap_err();
        assert!(err.to_string().contains("model 7") && err.to_string().contains("training_examples"), "{err}");
    }

    #[test]
    fn evaluation_costs_add_up() {
        let mut cost = EvaluationCost::default();
        let e = pb::ValueEstimate {
            rollouts: 100,
            mean_episode_length: 50.0,
            wall_time_seconds: 2.0,
            ..Default::default()
        };
        cost.add(&e, 3.0);
        cost.add(&e, 1.0);
        assert_eq!((cost.wall_s, cost.server_wall_s, cost.transitions), (4.0, 4.0, 10000.0));
        assert_eq!(cost.transitions_per_s, 2500.0);
    }
}
