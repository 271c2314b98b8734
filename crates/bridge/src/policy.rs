//! The policy network a [`CdsbConfig`] selects, for both the backward and the forward policy.

use candle_core::{Result as CResult, Tensor};
use candle_nn::VarBuilder;
use ope_core::ModelError;
use serde::{Deserialize, Serialize};

use crate::config::CdsbConfig;
use crate::net::{FrozenPolicy, FrozenResidualMlp, MlpWorkspace, PolicyNetwork, ResidualMlp};
use crate::transformer::{FeatureTransformer, FrozenTransformer, TransformerWorkspace};

/// Which network both policies use. Configs and checkpoints written before the transformer
/// existed carry no kind and load as the residual MLP.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum NetworkKind {
    /// [`ResidualMlp`], shaped by [`CdsbConfig::network`]: the default.
    #[default]
    ResidualMlp,
    /// [`FeatureTransformer`], shaped by [`CdsbConfig::transformer`].
    Transformer,
}

impl NetworkKind {
    /// Whether the backward policy's output layer starts at zero too (the forward one always
    /// does): CSDI zero-initialises the transformer's head.
    pub(crate) fn zero_head(self) -> bool {
        self == NetworkKind::Transformer
    }
}

/// A policy network of the kind a config selects.
#[derive(Debug, Clone)]
pub enum BridgeNetwork {
    /// A residual MLP.
    ResidualMlp(ResidualMlp),
    /// A feature-token transformer.
    Transformer(FeatureTransformer),
}

impl BridgeNetwork {
    /// Builds the network `config.network_kind` names under `vb`.
    pub fn new(config: &CdsbConfig, target_dim: usize, condition_dim: usize, vb: VarBuilder) -> CResult<Self> {
        Ok(match config.network_kind {
            NetworkKind::ResidualMlp => {
                BridgeNetwork::ResidualMlp(ResidualMlp::new(&config.network, target_dim, condition_dim, vb)?)
            }
            NetworkKind::Transformer => {
                BridgeNetwork::Transformer(FeatureTransformer::new(&config.transformer, target_dim, condition_dim, vb)?)
            }
        })
    }
}

impl PolicyNetwork for BridgeNetwork {
    type Frozen = FrozenBridgeNetwork;

    fn forward(&self, r: &[f32], y: &Tensor, c: &Tensor) -> CResult<Tensor> {
        match self {
            BridgeNetwork::ResidualMlp(n) => n.forward(r, y, c),
            BridgeNetwork::Transformer(n) => n.forward(r, y, c),
        }
    }

    fn freeze(&self) -> Result<FrozenBridgeNetwork, ModelError> {
        Ok(match self {
            BridgeNetwork::ResidualMlp(n) => FrozenBridgeNetwork::ResidualMlp(n.freeze()?),
            BridgeNetwork::Transformer(n) => FrozenBridgeNetwork::Transformer(n.freeze()?),
        })
    }
}

/// The frozen [`BridgeNetwork`].
#[derive(Debug, Clone)]
pub enum FrozenBridgeNetwork {
    /// A frozen residual MLP.
    ResidualMlp(FrozenResidualMlp),
    /// A frozen feature-token transformer.
    Transformer(FrozenTransformer),
}

/// Buffers of a [`FrozenBridgeNetwork`].
#[derive(Debug)]
pub enum BridgeWorkspace {
    /// Of a residual MLP.
    ResidualMlp(MlpWorkspace),
    /// Of a feature-token transformer.
    Transformer(TransformerWorkspace),
}

const WRONG_WORKSPACE: &str = "a workspace is used with the network that allocated it";

impl FrozenPolicy for FrozenBridgeNetwork {
    type Workspace = BridgeWorkspace;

    fn target_dim(&self) -> usize {
        match self {
            FrozenBridgeNetwork::ResidualMlp(n) => n.target_dim(),
            FrozenBridgeNetwork::Transformer(n) => n.target_dim(),
        }
    }

    fn condition_dim(&self) -> usize {
        match self {
            FrozenBridgeNetwork::ResidualMlp(n) => n.condition_dim(),
            FrozenBridgeNetwork::Transformer(n) => n.condition_dim(),
        }
    }

    fn workspace(&self, rows: usize) -> BridgeWorkspace {
        match self {
            FrozenBridgeNetwork::ResidualMlp(n) => BridgeWorkspace::ResidualMlp(n.workspace(rows)),
            FrozenBridgeNetwork::Transformer(n) => BridgeWorkspace::Transformer(n.workspace(rows)),
        }
    }

    fn set_condition(&self, ws: &mut BridgeWorkspace, c: &[f32]) {
        match (self, ws) {
            (FrozenBridgeNetwork::ResidualMlp(n), BridgeWorkspace::ResidualMlp(w)) => n.set_condition(w, c),
            (FrozenBridgeNetwork::Transformer(n), BridgeWorkspace::Transformer(w)) => n.set_condition(w, c),
            _ => panic!("{WRONG_WORKSPACE}"),
        }
    }

    fn evaluate(&self, ws: &mut BridgeWorkspace, r: f32, y: &[f32], out: &mut [f32]) {
        match (self, ws) {
            (FrozenBridgeNetwork::ResidualMlp(n), BridgeWorkspace::ResidualMlp(w)) => n.evaluate(w, r, y, out),
            (FrozenBridgeNetwork::Transformer(n), BridgeWorkspace::Transformer(w)) => n.evaluate(w, r, y, out),
            _ => panic!("{WRONG_WORKSPACE}"),
        }
    }
}
