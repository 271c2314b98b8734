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

/// A client's key on a create request: a retry with the same `request_id` by the same principal
/// gets what the first request created, and the same id with another `digest` is refused
/// ([`crate::StoreError::RequestIdReused`]).
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct RequestKey {
    /// The client's id of the request, unique per principal.
    pub request_id: String,
    /// A digest of everything else in the request, which a true retry repeats exactly.
    pub digest: String,
}
