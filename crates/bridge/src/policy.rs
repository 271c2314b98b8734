//! The policy network a [`CdsbConfig`] selects, for both the backward and the forward policy.

use candle_core::{Result as CResult, Tensor};
use candle_nn::VarBuilder;
use ope_core::ModelError;
use serde::{Deserialize, Serialize};

use crate::config::CdsbConfig;
use crate::net::{FrozenPolicy, FrozenResidualMlp, MlpWorkspace, PolicyNetwork, ResidualMlp};
use crate::sde::{Sde, SdeConfig};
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

/// The input scale `c_in(r) = 1/√(m(r)² + s(r)²)` of EDM-style preconditioning for standardised
/// targets (σ_data = 1): the noisy target `m y + s ε` then reaches the network at unit variance
/// at every diffusion time instead of at scale up to σmax (VE). It is 1 for the VP SDE.
#[derive(Debug, Clone, Copy, PartialEq)]
pub(crate) struct InputScale(Option<SdeConfig>);

impl InputScale {
    pub(crate) fn of(config: &CdsbConfig) -> Self {
        InputScale(config.precondition.then_some(config.sde))
    }

    pub(crate) fn at(self, r: f64) -> f32 {
        match self.0 {
            Some(sde) => {
                let (m, s) = sde.marginal(r);
                (1.0 / (m * m + s * s).sqrt()) as f32
            }
            None => 1.0,
        }
    }
}

/// A policy network of the kind a config selects, with the config's input preconditioning.
#[derive(Debug, Clone)]
pub struct BridgeNetwork {
    net: Network,
    scale: InputScale,
}

#[derive(Debug, Clone)]
enum Network {
    ResidualMlp(ResidualMlp),
    Transformer(FeatureTransformer),
}

impl BridgeNetwork {
    /// Builds the network `config.network_kind` names under `vb`.
    pub fn new(config: &CdsbConfig, target_dim: usize, condition_dim: usize, vb: VarBuilder) -> CResult<Self> {
        let net = match config.network_kind {
            NetworkKind::ResidualMlp => {
                Network::ResidualMlp(ResidualMlp::new(&config.network, target_dim, condition_dim, vb)?)
            }
            NetworkKind::Transformer => {
                Network::Transformer(FeatureTransformer::new(&config.transformer, target_dim, condition_dim, vb)?)
            }
        };
        Ok(BridgeNetwork { net, scale: InputScale::of(config) })
    }
}

impl PolicyNetwork for BridgeNetwork {
    type Frozen = FrozenBridgeNetwork;

    fn forward(&self, r: &[f32], y: &Tensor, c: &Tensor) -> CResult<Tensor> {
        let y = match self.scale.0 {
            Some(_) => {
                let scales: Vec<f32> = r.iter().map(|&ri| self.scale.at(ri as f64)).collect();
                y.broadcast_mul(&Tensor::from_vec(scales, (r.len(), 1), y.device())?.to_dtype(y.dtype())?)?
            }
            None => y.clone(),
        };
        match &self.net {
            Network::ResidualMlp(n) => n.forward(r, &y, c),
            Network::Transformer(n) => n.forward(r, &y, c),
        }
    }

    fn freeze(&self) -> Result<FrozenBridgeNetwork, ModelError> {
        let net = match &self.net {
            Network::ResidualMlp(n) => FrozenNetwork::ResidualMlp(n.freeze()?),
            Network::Transformer(n) => FrozenNetwork::Transformer(n.freeze()?),
        };
        Ok(FrozenBridgeNetwork { net, scale: self.scale })
    }
}

/// The frozen [`BridgeNetwork`].
#[derive(Debug, Clone)]
pub struct FrozenBridgeNetwork {
    net: FrozenNetwork,
    scale: InputScale,
}

#[derive(Debug, Clone)]
enum FrozenNetwork {
    ResidualMlp(FrozenResidualMlp),
    Transformer(FrozenTransformer),
}

/// Buffers of a [`FrozenBridgeNetwork`].
#[derive(Debug)]
pub struct BridgeWorkspace {
    inner: Workspace,
    /// The preconditioned input.
    scaled: Vec<f32>,
}

#[derive(Debug)]
enum Workspace {
    ResidualMlp(MlpWorkspace),
    Transformer(TransformerWorkspace),
}

const WRONG_WORKSPACE: &str = "a workspace is used with the network that allocated it";

impl FrozenPolicy for FrozenBridgeNetwork {
    type Workspace = BridgeWorkspace;

    fn target_dim(&self) -> usize {
        match &self.net {
            FrozenNetwork::ResidualMlp(n) => n.target_dim(),
            FrozenNetwork::Transformer(n) => n.target_dim(),
        }
    }

    fn condition_dim(&self) -> usize {
        match &self.net {
            FrozenNetwork::ResidualMlp(n) => n.condition_dim(),
            FrozenNetwork::Transformer(n) => n.condition_dim(),
        }
    }

    fn workspace(&self, rows: usize) -> BridgeWorkspace {
        let inner = match &self.net {
            FrozenNetwork::ResidualMlp(n) => Workspace::ResidualMlp(n.workspace(rows)),
            FrozenNetwork::Transformer(n) => Workspace::Transformer(n.workspace(rows)),
        };
        let scaled = if self.scale.0.is_some() { vec![0.0; rows * self.target_dim()] } else { Vec::new() };
        BridgeWorkspace { inner, scaled }
    }

    fn set_condition(&self, ws: &mut BridgeWorkspace, c: &[f32]) {
        match (&self.net, &mut ws.inner) {
            (FrozenNetwork::ResidualMlp(n), Workspace::ResidualMlp(w)) => n.set_condition(w, c),
            (FrozenNetwork::Transformer(n), Workspace::Transformer(w)) => n.set_condition(w, c),
            _ => panic!("{WRONG_WORKSPACE}"),
        }
    }

    fn evaluate(&self, ws: &mut BridgeWorkspace, r: f32, y: &[f32], out: &mut [f32]) {
        let y = match self.scale.0 {
            Some(_) => {
                let c_in = self.scale.at(r as f64);
                let scaled = &mut ws.scaled[..y.len()];
                scaled.iter_mut().zip(y).for_each(|(d, &v)| *d = c_in * v);
                &ws.scaled[..y.len()]
            }
            None => y,
        };
        match (&self.net, &mut ws.inner) {
            (FrozenNetwork::ResidualMlp(n), Workspace::ResidualMlp(w)) => n.evaluate(w, r, y, out),
            (FrozenNetwork::Transformer(n), Workspace::Transformer(w)) => n.evaluate(w, r, y, out),
            _ => panic!("{WRONG_WORKSPACE}"),
        }
    }
}
