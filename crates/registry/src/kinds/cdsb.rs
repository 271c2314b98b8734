//! `cdsb`: the conditional diffusion Schrödinger bridge model of `ope-bridge`.

use std::sync::Arc;

use ope_bridge::{
    train_cdsb, CdsbConfig, CdsbModel, LrSchedule, ReferenceMean, SamplerConfig, SdeConfig, SigmaSchedule,
    DEFAULT_SAMPLER,
};
use ope_core::{Checkpoint, ModelError, TrainingMonitor};
use ope_nn::TrainingData;
use ope_proto::v1 as pb;
use ope_proto::v1::create_training_job_request::Hyperparameters;

use crate::{LoadOptions, LoadedMember, ModelKind, TrainedMember};

/// The CDSB transition model.
pub(crate) struct CdsbKind;

/// Config paths of the fields `ope.v1.CdsbHyperparameters` sets, with their proto names, so that
/// a validation error names the field the client sent.
const PROTO_FIELDS: &[(&str, &str)] = &[
    ("network.hidden", "hidden_size"),
    ("network.blocks", "blocks"),
    ("dsm.steps", "dsm_steps"),
    ("bridge.stages", "bridge_stages"),
    ("bridge.steps_per_epoch", "bridge_steps"),
    ("steps", "sampling_steps"),
    ("optim.batch_size", "batch_size"),
    ("dsm.lr", "learning_rate"),
    ("bridge.lr", "bridge_learning_rate"),
    ("sde.sigma_max", "sigma_max"),
    ("sde.sigma_min", "sigma_min"),
    ("head_training.steps", "head_steps"),
    ("sampler.steps", "sampler_steps"),
];

/// DPM-Solver++(2M) steps when a request names the solver without `sampler_steps`.
const DPM_SOLVER_STEPS: usize = 15;
/// Heun steps when a request names the solver without `sampler_steps`: 15 network calls, as
/// DPM-Solver++(2M) makes by default.
const HEUN_STEPS: usize = 8;

/// The sampler `sampler` and `sampler_steps` of the request select, from the config's.
fn sampler(current: SamplerConfig, h: &pb::CdsbHyperparameters) -> Result<SamplerConfig, String> {
    let schedule = SigmaSchedule::default();
    let chosen = match pb::CdsbSampler::try_from(h.sampler) {
        Ok(pb::CdsbSampler::Unspecified) => current,
        Ok(pb::CdsbSampler::EulerMaruyama) => SamplerConfig::EulerMaruyama,
        Ok(pb::CdsbSampler::DpmSolver2m) => SamplerConfig::DpmSolver2M { steps: DPM_SOLVER_STEPS, schedule },
        Ok(pb::CdsbSampler::DpmSolver2mSde) => DEFAULT_SAMPLER,
        Ok(pb::CdsbSampler::Heun) => SamplerConfig::Heun { steps: HEUN_STEPS, schedule },
        Err(_) => return Err(format!("cdsb.sampler: unknown value {}", h.sampler)),
    };
    Ok(match (chosen, h.sampler_steps) {
        (_, None) => chosen,
        (SamplerConfig::EulerMaruyama, Some(_)) => {
            return Err("cdsb.sampler_steps: Euler–Maruyama samples on the sampling_steps grid; \
                        set sampling_steps instead"
                .into())
        }
        (SamplerConfig::DpmSolver2M { schedule, .. }, Some(n)) => {
            SamplerConfig::DpmSolver2M { steps: n as usize, schedule }
        }
        (SamplerConfig::DpmSolver2MSde { schedule, .. }, Some(n)) => {
            SamplerConfig::DpmSolver2MSde { steps: n as usize, schedule }
        }
        (SamplerConfig::Heun { schedule, .. }, Some(n)) => SamplerConfig::Heun { steps: n as usize, schedule },
    })
}

impl ModelKind for CdsbKind {
    type Config = CdsbConfig;
    const NAME: &'static str = ope_bridge::KIND;
    const PROTO: pb::ModelKind = pb::ModelKind::Cdsb;
    const HAS_SAMPLER_STEPS: bool = true;
    /// A bootstrap ensemble: a single model's interval cannot count its own uncertainty about
    /// targets that act unlike the behaviour policy, and five members with their out-of-bag
    /// behaviour check covered every development target at under half the targets' spread
    /// (`docs/scoring.md`, "An ensemble's behaviour check on its out-of-bag episodes").
    const DEFAULT_ENSEMBLE_SIZE: usize = 5;

    fn apply_hyperparameters(c: &mut CdsbConfig, h: &Hyperparameters) -> Result<(), String> {
        let Hyperparameters::Cdsb(h) = h else { return Err(super::foreign(Self::NAME)) };
        let widen = |v: Option<u32>| v.map(|v| v as usize);
        c.network.hidden = widen(h.hidden_size).unwrap_or(c.network.hidden);
        c.network.blocks = widen(h.blocks).unwrap_or(c.network.blocks);
        c.dsm.steps = h.dsm_steps.map_or(c.dsm.steps, u64::from);
        c.bridge.stages = widen(h.bridge_stages).unwrap_or(c.bridge.stages);
        c.bridge.steps_per_epoch = h.bridge_steps.map_or(c.bridge.steps_per_epoch, u64::from);
        c.steps = widen(h.sampling_steps).unwrap_or(c.steps);
        c.optim.batch_size = widen(h.batch_size).unwrap_or(c.optim.batch_size);
        c.dsm.lr = h.learning_rate.unwrap_or(c.dsm.lr);
        c.bridge.lr = h.bridge_learning_rate.unwrap_or(c.bridge.lr);
        c.dsm.lr_schedule = match pb::LearningRateSchedule::try_from(h.learning_rate_schedule) {
            Ok(pb::LearningRateSchedule::Unspecified) => c.dsm.lr_schedule,
            Ok(pb::LearningRateSchedule::Constant) => LrSchedule::Constant,
            Ok(pb::LearningRateSchedule::Cosine) => LrSchedule::Cosine,
            Err(_) => return Err(format!("cdsb.learning_rate_schedule: unknown value {}", h.learning_rate_schedule)),
        };
        c.head_training.steps = h.head_steps.map_or(c.head_training.steps, u64::from);
        c.sampler = sampler(c.sampler, h)?;
        if !h.reference_hidden_sizes.is_empty() {
            c.reference_model.hidden_sizes = h.reference_hidden_sizes.iter().map(|&w| w as usize).collect();
        }
        c.reference_model.steps = h.reference_steps.map_or(c.reference_model.steps, u64::from);
        c.reference = match pb::CdsbReference::try_from(h.reference) {
            Ok(pb::CdsbReference::Unspecified) => c.reference,
            Ok(pb::CdsbReference::None) => ReferenceMean::None,
            Ok(pb::CdsbReference::Linear) => ReferenceMean::Linear,
            Ok(pb::CdsbReference::Gaussian) => ReferenceMean::Gaussian,
            Err(_) => return Err(format!("cdsb.reference: unknown value {}", h.reference)),
        };
        if h.sigma_min.is_some() || h.sigma_max.is_some() {
            let SdeConfig::Ve(ve) = &mut c.sde else {
                return Err("cdsb.sigma_max: σ settings apply to the VE schedule only".into());
            };
            ve.sigma_min = h.sigma_min.unwrap_or(ve.sigma_min);
            if let Some(sigma_max) = h.sigma_max {
                // A σmax the client chose is used as given, not replaced by the data's.
                ve.sigma_max = sigma_max;
                c.sigma_max_from_data = false;
            }
        }
        Ok(())
    }

    fn validate(c: &CdsbConfig) -> Result<(), String> {
        c.validate().map_err(|message| {
            let proto = PROTO_FIELDS
                .iter()
                .find_map(|(path, name)| message.strip_prefix(&format!("{path}:")).map(|rest| (name, rest)));
            // The reference model's fields are `reference_hidden_sizes` and `reference_steps`.
            match (proto, message.strip_prefix("reference_model.")) {
                (Some((name, rest)), _) => format!("cdsb.{name}:{rest}"),
                (None, Some(rest)) => format!("cdsb.reference_{rest}"),
                (None, None) => format!("cdsb: {message}"),
            }
        })
    }

    fn train(
        c: &CdsbConfig,
        data: &TrainingData,
        seed: u64,
        monitor: &mut dyn TrainingMonitor,
        resume: Option<&Checkpoint>,
    ) -> Result<TrainedMember, ModelError> {
        let trained = train_cdsb(data, c, seed, monitor, resume)?;
        let (config_json, weights) = trained.model.to_checkpoint();
        Ok(TrainedMember { config_json, weights, metrics: trained.metrics })
    }

    fn load(config_json: &str, weights: &[u8], options: &LoadOptions) -> Result<LoadedMember, ModelError> {
        let mut model = CdsbModel::from_checkpoint(config_json, weights)?.with_threads(options.sampler_threads);
        if let Some(steps) = options.sampler_steps {
            model = model.with_sampler_steps(steps)?;
        }
        Ok(LoadedMember::Transition(Arc::new(model)))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn validation_errors_name_the_proto_field() {
        let mut c = CdsbConfig::default();
        c.network.hidden = 5000;
        assert_eq!(CdsbKind::validate(&c).unwrap_err(), "cdsb.hidden_size: 5000 is outside [1, 4096]");
        let c = CdsbConfig { t0: 2.0, ..Default::default() };
        assert!(CdsbKind::validate(&c).unwrap_err().starts_with("cdsb: t0"));
    }

    fn resolve(h: pb::CdsbHyperparameters) -> Result<CdsbConfig, String> {
        let mut c = CdsbConfig::default();
        CdsbKind::apply_hyperparameters(&mut c, &Hyperparameters::Cdsb(h))?;
        CdsbKind::validate(&c)?;
        Ok(c)
    }

    #[test]
    fn the_learning_rate_schedule_maps_onto_the_dsm_config() {
        let schedule = |v: i32| resolve(pb::CdsbHyperparameters { learning_rate_schedule: v, ..Default::default() });
        assert_eq!(schedule(0).unwrap().dsm.lr_schedule, CdsbConfig::default().dsm.lr_schedule);
        assert_eq!(schedule(pb::LearningRateSchedule::Constant as i32).unwrap().dsm.lr_schedule, LrSchedule::Constant);
        assert_eq!(schedule(pb::LearningRateSchedule::Cosine as i32).unwrap().dsm.lr_schedule, LrSchedule::Cosine);
        assert_eq!(schedule(7).unwrap_err(), "cdsb.learning_rate_schedule: unknown value 7");
    }

    #[test]
    fn the_bridge_learning_rate_maps_onto_the_stages_and_is_range_checked() {
        let lr = |v| resolve(pb::CdsbHyperparameters { bridge_learning_rate: Some(v), ..Default::default() });
        assert_eq!(resolve(pb::CdsbHyperparameters::default()).unwrap().bridge.lr, CdsbConfig::default().bridge.lr);
        assert_eq!(lr(3e-4).unwrap().bridge.lr, 3e-4);
        assert_eq!(lr(2.0).unwrap_err(), "cdsb.bridge_learning_rate: 2 is outside [0.00000001, 1]");
    }

    #[test]
    fn sampler_and_its_steps_map_onto_the_config_with_named_errors() {
        let schedule = SigmaSchedule::default();
        let default = resolve(pb::CdsbHyperparameters::default()).unwrap();
        assert_eq!(default.sampler, CdsbConfig::default().sampler);
        assert_eq!(default.sampler, DEFAULT_SAMPLER);
        let sde = pb::CdsbHyperparameters { sampler: pb::CdsbSampler::DpmSolver2mSde as i32, ..Default::default() };
        assert_eq!(resolve(sde.clone()).unwrap().sampler, DEFAULT_SAMPLER);
        let sde_steps = pb::CdsbHyperparameters { sampler_steps: Some(20), ..sde };
        assert_eq!(resolve(sde_steps).unwrap().sampler, SamplerConfig::DpmSolver2MSde { steps: 20, schedule });
        let steps = |n| pb::CdsbHyperparameters {
            sampler: pb::CdsbSampler::DpmSolver2m as i32,
            sampler_steps: Some(n),
            ..Default::default()
        };
        assert_eq!(resolve(steps(12)).unwrap().sampler, SamplerConfig::DpmSolver2M { steps: 12, schedule });
        let dpm = pb::CdsbHyperparameters { sampler: pb::CdsbSampler::DpmSolver2m as i32, ..Default::default() };
        let default_steps = SamplerConfig::DpmSolver2M { steps: DPM_SOLVER_STEPS, schedule };
        assert_eq!(resolve(dpm).unwrap().sampler, default_steps);
        let heun = pb::CdsbHyperparameters { sampler: pb::CdsbSampler::Heun as i32, ..Default::default() };
        assert_eq!(resolve(heun).unwrap().sampler, SamplerConfig::Heun { steps: HEUN_STEPS, schedule });
        let em = pb::CdsbHyperparameters {
            sampler: pb::CdsbSampler::EulerMaruyama as i32,
            sampling_steps: Some(80),
            ..Default::default()
        };
        let c = resolve(em.clone()).unwrap();
        assert_eq!((c.sampler, c.steps), (SamplerConfig::EulerMaruyama, 80));
        let err = resolve(pb::CdsbHyperparameters { sampler_steps: Some(10), ..em }).unwrap_err();
        assert!(err.starts_with("cdsb.sampler_steps: Euler–Maruyama samples on the sampling_steps grid"), "{err}");
        assert_eq!(resolve(steps(0)).unwrap_err(), "cdsb.sampler_steps: 0 is outside [1, 1000]");
        assert_eq!(resolve(steps(1001)).unwrap_err(), "cdsb.sampler_steps: 1001 is outside [1, 1000]");
        let unknown = pb::CdsbHyperparameters { sampler: 9, ..Default::default() };
        assert_eq!(resolve(unknown).unwrap_err(), "cdsb.sampler: unknown value 9");
    }

    #[test]
    fn the_gaussian_reference_and_its_model_map_onto_the_config_with_named_errors() {
        let h = pb::CdsbHyperparameters {
            reference: pb::CdsbReference::Gaussian as i32,
            reference_hidden_sizes: vec![32, 16],
            reference_steps: Some(700),
            ..Default::default()
        };
        let c = resolve(h.clone()).unwrap();
        assert_eq!(c.reference, ReferenceMean::Gaussian);
        assert_eq!((c.reference_model.hidden_sizes.clone(), c.reference_model.steps), (vec![32, 16], 700));
        let zero_width = pb::CdsbHyperparameters { reference_hidden_sizes: vec![32, 0], ..h.clone() };
        assert_eq!(resolve(zero_width).unwrap_err(), "cdsb.reference_hidden_sizes[1]: 0 is outside [1, 4096]");
        let no_steps = pb::CdsbHyperparameters { reference_steps: Some(0), ..h };
        assert_eq!(resolve(no_steps).unwrap_err(), "cdsb.reference_steps: 0 is outside [1, 10000000]");
    }
}
