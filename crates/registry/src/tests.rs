use super::*;
use ope_bridge::{CdsbConfig, HeadConfig, ResidualMlpConfig};
use ope_core::{ControlFlow, TrainingProgress};
use ope_gaussian::GaussianConfig;
use ope_proto::v1 as pb;

#[derive(Default)]
struct Recorder {
    checkpoints: Vec<Checkpoint>,
    stages: Vec<String>,
}

impl TrainingMonitor for Recorder {
    fn progress(&mut self, p: &TrainingProgress) -> ControlFlow {
        self.stages.push(p.stage.clone());
        ControlFlow::Continue
    }
    fn checkpoint(&mut self, c: Checkpoint) {
        self.checkpoints.push(c);
    }
}

/// s' = 0.5 s + a, r = s, 10 episodes of 20 steps.
fn data() -> Dataset {
    let mut d = Dataset::empty(1, 1, false);
    for e in 0..10 {
        let mut s = e as f32 / 10.0;
        for t in 0..20 {
            let a = ((e * 7 + t * 3) % 11) as f32 / 11.0 - 0.5;
            let next = 0.5 * s + a;
            d.observations.push(s);
            d.actions.push(a);
            d.rewards.push(s);
            d.next_observations.push(next);
            d.terminals.push(false);
            d.truncations.push(t == 19);
            s = next;
        }
        d.episode_ids.push(format!("ep{e}"));
        d.episode_offsets.push(d.rewards.len());
    }
    d
}

fn gaussian() -> Kind {
    Kind::from_name("gaussian").unwrap()
}

fn tiny_gaussian(members: usize) -> TrainingSpec {
    let config = GaussianConfig {
        hidden_sizes: vec![8],
        steps: 40,
        batch_size: 32,
        eval_every: 10,
        checkpoint_every: 20,
        ..Default::default()
    };
    TrainingSpec::new(gaussian(), &config, members).unwrap()
}

/// A few steps of every registered kind. A new kind adds its tiny config here.
fn tiny(kind: Kind) -> TrainingSpec {
    match kind.name() {
        "gaussian" => tiny_gaussian(1),
        "cdsb" => {
            let mut c = CdsbConfig {
                network: ResidualMlpConfig { hidden: 8, blocks: 1, time_embed: 4, ..Default::default() },
                heads: HeadConfig { hidden: 8, layers: 1, use_next_state: true },
                ..Default::default()
            };
            (c.steps, c.dsm.steps, c.dsm.eval_every, c.bridge.stages, c.head_training.steps) = (4, 10, 5, 0, 5);
            (c.metric.rows, c.metric.samples, c.optim.batch_size) = (8, 2, 16);
            TrainingSpec::new(kind, &c, 1).unwrap()
        }
        "fqe" => {
            let policy = ope_core::MlpPolicy::linear(
                vec![0.0],
                vec![1.0],
                vec![vec![-0.5]],
                vec![0.0],
                vec![0.2],
                vec![-1.0],
                vec![1.0],
            )
            .unwrap();
            let c = ope_fqe::FqeConfig {
                policy: Some(policy),
                horizon: 5,
                hidden_sizes: vec![8],
                steps: 20,
                batch_size: 16,
                eval_every: 10,
                ..Default::default()
            };
            TrainingSpec::new(kind, &c, 1).unwrap()
        }
        other => panic!("add a tiny config for model kind {other}"),
    }
}

#[test]
fn every_kind_is_validated_on_the_same_episodes() {
    let d = data();
    let split = EpisodeSplit::new(d.episode_count(), 0.3, 9).unwrap();
    let want: Vec<&str> = split.validation.iter().map(|&e| d.episode_ids[e].as_str()).collect();
    let validation_rows = split.select(&d).validation.len() as u64;
    for kind in Kind::all() {
        let trained = train(&tiny(kind), &d, 0.3, 9, &mut Recorder::default(), None).unwrap();
        assert_eq!(trained.metrics["validation_episodes"], serde_json::json!(want), "{kind}");
        // The kind itself saw exactly those rows as its validation split.
        let seen = ["validation_transitions", "validation_rows"].iter().find_map(|k| trained.metrics[*k].as_u64());
        assert_eq!(seen, Some(validation_rows), "{kind}: {}", trained.metrics);
        assert!(trained.metrics["training_examples"].as_u64().unwrap() > 0, "{kind}");
        let loaded = load(kind, &trained.config_json, &trained.weights, &LoadOptions::default()).unwrap();
        match (kind.name(), &loaded) {
            ("fqe", LoadedModel::ActionValue(members)) => assert_eq!(members[0].horizon(), 5),
            (name, LoadedModel::Transition(members)) => assert_eq!(members[0].kind(), name),
            (name, _) => panic!("{name} loaded as the wrong sort of model"),
        }
    }
}

#[test]
fn no_ensemble_member_trains_on_a_validation_episode() {
    let d = data();
    let split = EpisodeSplit::new(d.episode_count(), 0.3, 4).unwrap();
    let held_out: Vec<String> = split.validation.iter().map(|&e| d.episode_ids[e].clone()).collect();
    let mut seen = Vec::new();
    ensemble::train(4, &split, &d, 4, &mut Recorder::default(), None, |data, _, _, _| {
        seen.push((data.train.episode_ids.clone(), data.validation.episode_ids.clone()));
        Ok(TrainedMember {
            config_json: "{}".into(),
            weights: vec![],
            metrics: serde_json::json!({"training_examples": 1}),
        })
    })
    .unwrap();
    assert_eq!(seen.len(), 4);
    for (train_ids, validation_ids) in &seen {
        assert_eq!(validation_ids, &held_out);
        assert_eq!(train_ids.len(), split.train.len());
        assert!(train_ids.iter().all(|id| !held_out.contains(id)), "{train_ids:?} overlaps {held_out:?}");
    }
    assert_ne!(seen[0].0, seen[1].0, "members draw different resamples");
}

#[test]
fn each_member_records_the_training_episodes_its_resample_left_out() {
    let d = data();
    let split = EpisodeSplit::new(d.episode_count(), 0.3, 4).unwrap();
    let training: std::collections::BTreeSet<String> = split.train.iter().map(|&e| d.episode_ids[e].clone()).collect();
    let mut seen = Vec::new();
    ensemble::train(3, &split, &d, 4, &mut Recorder::default(), None, |data, _, _, _| {
        seen.push(data.train.episode_ids.iter().cloned().collect::<std::collections::BTreeSet<String>>());
        Ok(TrainedMember { config_json: "{}".into(), weights: vec![], metrics: serde_json::json!({}) })
    })
    .unwrap();
    let out_of_bag: Vec<Vec<String>> = crate::out_of_bag_episodes(&split, 4, 3)
        .iter()
        .map(|list| list.iter().map(|&e| d.episode_ids[e].clone()).collect())
        .collect();
    assert_eq!(out_of_bag.len(), 3);
    for (trained_on, left_out) in seen.iter().zip(&out_of_bag) {
        assert!(!left_out.is_empty(), "a resample of {} episodes leaves some out", split.train.len());
        assert!(left_out.iter().all(|id| !trained_on.contains(id)), "{left_out:?} were trained on");
        let union: std::collections::BTreeSet<String> = trained_on.iter().chain(left_out).cloned().collect();
        assert_eq!(union, training);
    }
    let trained = train(&tiny_gaussian(2), &d, 0.1, 3, &mut Recorder::default(), None).unwrap();
    let m = &trained.metrics;
    assert_eq!(m["out_of_bag_episodes"].as_array().map(Vec::len), Some(2), "{m}");
    // The stored self-check scores transitions on the validation split alone and compares the
    // behaviour value on every episode some member never trained on as well.
    let validation = m["validation_episodes"].as_array().unwrap().len();
    let out_of_bag: std::collections::BTreeSet<&str> = m["out_of_bag_episodes"]
        .as_array()
        .unwrap()
        .iter()
        .flat_map(|l| l.as_array().unwrap())
        .filter_map(|e| e.as_str())
        .collect();
    assert_eq!(m["self_check"]["held_out_episodes"].as_u64(), Some(validation as u64), "{m}");
    let compared = m["self_check"]["behavior_value"][0]["episodes"].as_u64().unwrap() as usize;
    assert!(
        compared > validation && compared <= validation + out_of_bag.len(),
        "{compared} of {validation} + {}",
        out_of_bag.len()
    );
}

#[test]
fn ensembles_train_store_load_and_resume() {
    let d = data();
    let mut log = Recorder::default();
    let trained = train(&tiny_gaussian(2), &d, 0.1, 3, &mut log, None).unwrap();
    assert!(log.stages.iter().any(|s| s.starts_with("member 2/2")));
    let loaded = load(gaussian(), &trained.config_json, &trained.weights, &LoadOptions::default()).unwrap();
    assert_eq!((loaded.transition_members().unwrap().len(), loaded.observation_dim(), loaded.action_dim()), (2, 1, 1));
    let member_examples: u64 =
        (0..2).map(|i| trained.metrics["members"][i]["training_examples"].as_u64().unwrap()).sum();
    assert_eq!(trained.metrics["training_examples"], member_examples);

    // From the checkpoint between the members: member 1 is kept as it was.
    let between = log
        .checkpoints
        .iter()
        .find(|c| c.state.contains("\"member\":1") && c.state.contains("\"inner\":null"))
        .unwrap();
    let resumed = train(&tiny_gaussian(2), &d, 0.1, 3, &mut Recorder::default(), Some(between)).unwrap();
    let first = |t: &TrainedModel| stored::decode(&t.config_json, &t.weights).unwrap()[0].1.to_vec();
    assert_eq!(first(&resumed), first(&trained));
    // From inside the second member: it continues and the ensemble completes, as uninterrupted.
    let inside = log
        .checkpoints
        .iter()
        .find(|c| c.state.contains("\"member\":1") && !c.state.contains("\"inner\":null"))
        .unwrap();
    let resumed = train(&tiny_gaussian(2), &d, 0.1, 3, &mut Recorder::default(), Some(inside)).unwrap();
    assert_eq!(resumed.weights, trained.weights);

    let single = train(&tiny_gaussian(1), &d, 0.1, 3, &mut Recorder::default(), None).unwrap();
    assert_eq!(load(gaussian(), &single.config_json, &single.weights, &LoadOptions::default()).unwrap().len(), 1);
    let zero = TrainingSpec { ensemble_size: 0, ..tiny_gaussian(1) };
    assert!(matches!(train(&zero, &d, 0.1, 3, &mut Recorder::default(), None), Err(ModelError::InvalidConfig(_))));
}

#[test]
fn requests_resolve_to_checked_configs_that_name_the_field() {
    let cdsb = Kind::from_proto(pb::ModelKind::Cdsb as i32).unwrap();
    assert_eq!(cdsb.name(), "cdsb");
    assert!(Kind::from_proto(pb::ModelKind::Unspecified as i32).is_none());
    assert!(Kind::from_name("nope").is_err());

    let wide =
        Hyperparameters::Gaussian(pb::GaussianHyperparameters { hidden_sizes: vec![64, 0], ..Default::default() });
    let err = TrainingSpec::from_request(gaussian(), Some(&wide), 1).unwrap_err().to_string();
    assert!(err.contains("gaussian.hidden_sizes[1]: 0 is outside [1, 4096]"), "{err}");
    let err = TrainingSpec::from_request(cdsb, Some(&wide), 1).unwrap_err().to_string();
    assert!(err.contains("do not belong to model kind cdsb"), "{err}");
    let big = Hyperparameters::Cdsb(pb::CdsbHyperparameters { hidden_size: Some(5000), ..Default::default() });
    let err = TrainingSpec::from_request(cdsb, Some(&big), 1).unwrap_err().to_string();
    assert!(err.contains("cdsb.hidden_size: 5000"), "{err}");
    let ok = Hyperparameters::Cdsb(pb::CdsbHyperparameters { bridge_stages: Some(0), ..Default::default() });
    let spec = TrainingSpec::from_request(cdsb, Some(&ok), 3).unwrap();
    assert_eq!(spec.hyperparameters["bridge"]["stages"], 0);
    assert!(TrainingSpec::from_request(cdsb, None, 33).unwrap_err().to_string().contains("ensemble_size"));
}

#[test]
fn fqe_requests_need_a_policy_and_a_horizon() {
    let fqe = Kind::from_proto(pb::ModelKind::Fqe as i32).unwrap();
    let err = TrainingSpec::from_request(fqe, None, 1).unwrap_err().to_string();
    assert!(err.contains("fqe.policy: the target policy is required"), "{err}");
    let policy = pb::Policy {
        name: "p".into(),
        kind: Some(pb::policy::Kind::Mlp(pb::MlpPolicy {
            layers: vec![pb::DenseLayer { weights: vec![0.5], bias: vec![0.0], activation: 0 }],
            noise_std: vec![0.3],
            ..Default::default()
        })),
    };
    let request = |policy: pb::Policy, horizon| {
        Hyperparameters::Fqe(pb::FqeHyperparameters { policy: Some(policy), horizon, ..Default::default() })
    };
    let err = TrainingSpec::from_request(fqe, Some(&request(policy.clone(), 0)), 1).unwrap_err().to_string();
    assert!(err.contains("fqe.horizon: 0 is outside [1, 10000]"), "{err}");
    let mut bad = policy.clone();
    if let Some(pb::policy::Kind::Mlp(m)) = &mut bad.kind {
        m.layers[0].activation = 99;
    }
    let err = TrainingSpec::from_request(fqe, Some(&request(bad, 10)), 1).unwrap_err().to_string();
    assert!(err.contains("fqe.policy.mlp.layers[0].activation: unknown value 99"), "{err}");
    let spec = TrainingSpec::from_request(fqe, Some(&request(policy, 10)), 2).unwrap();
    assert_eq!(
        (spec.hyperparameters["horizon"].as_u64(), spec.hyperparameters["gamma"].as_f64()),
        (Some(10), Some(1.0))
    );
    // Unbounded actions are stored as null and read back as infinite bounds.
    assert_eq!(spec.hyperparameters["policy"]["action_low"], serde_json::json!([null]));
    assert_eq!(TrainingSpec::from_json(fqe, &spec.to_json()).unwrap(), spec);
}

#[test]
fn an_evaluation_may_set_the_steps_of_a_diffusion_sampler_only() {
    use rand::SeedableRng;
    let d = data();
    let cdsb = Kind::from_name("cdsb").unwrap();
    assert!(cdsb.has_sampler_steps() && !gaussian().has_sampler_steps());
    let trained = train(&tiny(cdsb), &d, 0.3, 9, &mut Recorder::default(), None).unwrap();
    let next_states = |steps: Option<usize>| {
        let options = LoadOptions { sampler_steps: steps, ..LoadOptions::default() };
        let loaded = load(cdsb, &trained.config_json, &trained.weights, &options).unwrap();
        let mut rng = rand::rngs::StdRng::seed_from_u64(5);
        let model = &loaded.transition_members().unwrap()[0];
        model.step(&[0.1, -0.2, 0.3], &[0.0, 0.2, -0.4], &mut rng).unwrap().next_observations
    };
    let trained_steps = ope_bridge::DEFAULT_SAMPLER.network_calls(0);
    assert_eq!(next_states(None), next_states(Some(trained_steps)), "the trained setting is the default");
    assert_ne!(next_states(None), next_states(Some(2)), "two steps sample otherwise");
    let zero = LoadOptions { sampler_steps: Some(0), ..LoadOptions::default() };
    let Err(err) = load(cdsb, &trained.config_json, &trained.weights, &zero) else { panic!("0 steps loaded") };
    let err = err.to_string();
    assert!(err.contains("sampler_steps: 0 is outside [1, 1000]"), "{err}");
    let single = train(&tiny_gaussian(1), &d, 0.1, 3, &mut Recorder::default(), None).unwrap();
    let three = LoadOptions { sampler_steps: Some(3), ..LoadOptions::default() };
    let Err(err) = load(gaussian(), &single.config_json, &single.weights, &three) else {
        panic!("a gaussian model took sampler steps")
    };
    let err = err.to_string();
    assert!(err.contains("a gaussian model has no sampler steps"), "{err}");
}
