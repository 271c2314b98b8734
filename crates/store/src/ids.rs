use serde::{Deserialize, Serialize};

macro_rules! typed_id {
    ($(#[$doc:meta])* $name:ident) => {
        $(#[$doc])*
        #[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord, Serialize, Deserialize)]
        #[serde(transparent)]
        pub struct $name(pub i64);

        impl std::fmt::Display for $name {
            fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
                self.0.fmt(f)
            }
        }

        impl From<i64> for $name {
            fn from(id: i64) -> Self {
                $name(id)
            }
        }
    };
}

typed_id!(
    /// Id of a stored dataset.
    DatasetId
);
typed_id!(
    /// Id of a training job.
    JobId
);
typed_id!(
    /// Id of a trained model (an immutable set of weights).
    ModelId
);
typed_id!(
    /// Id of a stored evaluation.
    EvaluationId
);
