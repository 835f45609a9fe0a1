//! Training on the fixture bank: the loss goes down, checkpoints round-trip exactly, and a
//! resumed run reproduces an uninterrupted one bit for bit.

mod common;

use candle_core::Device;
use std::sync::Arc;
use viewbank_train::bank::Bank;
use viewbank_train::checkpoint;
use viewbank_train::config::{Generator, TrainConfig, Variant};
use viewbank_train::objectives::scalar;
use viewbank_train::run::{LOG_FILE, RunOptions, train};
use viewbank_train::sampler::EpochCache;
use viewbank_train::trainer::Trainer;

type R = Result<(), Box<dyn std::error::Error>>;

fn config(generator: Generator, steps: u64) -> TrainConfig {
    let mut c = TrainConfig::new(Variant::OcVlaPlusPlus, generator);
    (c.steps, c.batch, c.lr, c.seed) = (steps, 4, 3e-3, 11);
    c
}

/// Mean total loss of batch 0 over noise draws 0..8 (fixed data, fixed noise).
fn probe(t: &Trainer) -> Result<f64, Box<dyn std::error::Error>> {
    let hb = t.maker.make(0, &mut EpochCache::default())?;
    let mut sum = 0.0;
    for k in 0..8 {
        sum += scalar(&t.losses(&hb, 1000 + k)?.0)?;
    }
    Ok(sum / 8.0)
}

#[test]
fn training_on_the_fixture_bank_lowers_the_loss() -> R {
    let dir = common::bank();
    let bank = Arc::new(Bank::open(dir.path())?);
    for (generator, steps) in [(Generator::Ddpm, 40), (Generator::Flow, 25)] {
        let mut t = Trainer::new(Arc::clone(&bank), config(generator, steps), Device::Cpu)?;
        let before = probe(&t)?;
        let mut loader = t.loader(1, 2);
        for _ in 0..steps {
            let hb = loader.next_batch()?;
            t.train_step(&hb)?;
        }
        let after = probe(&t)?;
        eprintln!("{generator:?}: loss {before} → {after}");
        assert!(
            after < 0.95 * before,
            "{generator:?}: loss {before} → {after}"
        );
    }
    Ok(())
}

#[test]
fn checkpoint_save_load_gives_identical_predictions() -> R {
    let dir = common::bank();
    let run = tempfile::tempdir()?;
    let bank = Arc::new(Bank::open(dir.path())?);
    let mut t = Trainer::new(Arc::clone(&bank), config(Generator::Flow, 3), Device::Cpu)?;
    let mut loader = t.loader(0, 1);
    for _ in 0..2 {
        t.train_step(&loader.next_batch()?)?;
    }
    let ck = checkpoint::save(&t, run.path())?;
    let loaded = checkpoint::load_trainer(Arc::clone(&bank), &ck, Device::Cpu)?;
    assert_eq!(loaded.step, 2);
    assert_eq!(loaded.norm, t.norm);
    let hb = t.maker.make(7, &mut EpochCache::default())?;
    let (a, la) = t.losses(&hb, 5)?;
    let (b, lb) = loaded.losses(&hb, 5)?;
    assert_eq!(scalar(&a)?.to_bits(), scalar(&b)?.to_bits());
    assert_eq!((la.gen_c, la.gen_s, la.eq), (lb.gen_c, lb.gen_s, lb.eq));
    for (name, v) in &t.params.vars {
        let w = loaded.params.vars.get(name).ok_or("missing parameter")?;
        let d = (v.as_tensor() - w.as_tensor())?.abs()?.max_all()?;
        assert_eq!(scalar(&d)?, 0.0, "{name}");
    }
    // eval runs on the checkpoint and reports both view groups.
    let report = viewbank_train::eval::evaluate(
        &bank,
        run.path(),
        &Device::Cpu,
        &viewbank_train::eval::EvalOptions::default(),
    )?;
    assert_eq!(
        (
            report.frames,
            report.original.positions,
            report.synthesized.positions
        ),
        (3, 24, 240)
    );
    assert!(report.original.translation_cm.is_finite());
    Ok(())
}

#[test]
fn resume_reproduces_an_uninterrupted_run_exactly() -> R {
    let dir = common::bank();
    let (a, b) = (tempfile::tempdir()?, tempfile::tempdir()?);
    let cfg = config(Generator::Ddpm, 6);
    let opts = RunOptions {
        workers: 2,
        prefetch: 2,
        checkpoint_every: 3,
        resume: false,
    };
    let full = train(
        dir.path(),
        a.path(),
        cfg.clone(),
        Device::Cpu,
        &opts,
        &mut |_| {},
    )?;
    assert_eq!(full.steps, 6);
    // "Interrupted" after step 4: B holds A's step-3 checkpoint and a log running past it.
    let step3 = checkpoint::dir_name(3);
    copy_dir(&a.path().join(&step3), &b.path().join(&step3))?;
    std::fs::write(b.path().join(checkpoint::LATEST_FILE), format!("{step3}\n"))?;
    let log_a = std::fs::read_to_string(a.path().join(LOG_FILE))?;
    std::fs::write(
        b.path().join(LOG_FILE),
        log_a.lines().take(4).collect::<Vec<_>>().join("\n") + "\n",
    )?;
    let again = RunOptions {
        resume: true,
        workers: 0,
        ..opts.clone()
    };
    let resumed = train(
        dir.path(),
        b.path(),
        cfg.clone(),
        Device::Cpu,
        &again,
        &mut |_| {},
    )?;
    assert_eq!((resumed.started_at, resumed.steps), (3, 6));
    let last = checkpoint::dir_name(6);
    for file in [checkpoint::MODEL_FILE, checkpoint::OPTIMIZER_FILE] {
        let x = std::fs::read(a.path().join(&last).join(file))?;
        let y = std::fs::read(b.path().join(&last).join(file))?;
        assert!(x == y, "{file} differs after resume");
    }
    let losses = |text: &str| -> Vec<String> {
        text.lines()
            .map(|l| {
                let mut v: serde_json::Value = serde_json::from_str(l).unwrap_or_default();
                v.as_object_mut().map(|o| o.remove("step_ms"));
                v.to_string()
            })
            .collect()
    };
    let log_b = std::fs::read_to_string(b.path().join(LOG_FILE))?;
    assert_eq!(losses(&log_a), losses(&log_b));
    // Without --resume an existing run is refused; with other settings too.
    let e = train(
        dir.path(),
        b.path(),
        cfg.clone(),
        Device::Cpu,
        &opts,
        &mut |_| {},
    )
    .err();
    assert!(e.is_some_and(|e| e.is_usage()));
    let other = TrainConfig { lr: 1e-2, ..cfg };
    let e = train(
        dir.path(),
        b.path(),
        other,
        Device::Cpu,
        &again,
        &mut |_| {},
    )
    .err();
    assert!(e.is_some_and(|e| e.is_usage()));
    Ok(())
}

fn copy_dir(from: &std::path::Path, to: &std::path::Path) -> std::io::Result<()> {
    std::fs::create_dir_all(to)?;
    for e in std::fs::read_dir(from)? {
        let e = e?;
        std::fs::copy(e.path(), to.join(e.file_name()))?;
    }
    Ok(())
}

#[test]
fn a_lerobot_bank_trains_and_its_padding_is_masked() -> R {
    let dir = common::lerobot_bank();
    let bank = Arc::new(Bank::open(dir.path())?);
    assert_eq!((bank.len(), bank.horizon), (18, 8));
    // Episode 0 has 10 rows: frame 5's chunk has 5 real positions, frame 0's all 8.
    let mask = viewbank_train::data::valid_mask(&bank, 5);
    assert_eq!(mask, [1.0, 1.0, 1.0, 1.0, 1.0, 0.0, 0.0, 0.0]);
    assert_eq!(viewbank_train::data::valid_mask(&bank, 0), [1.0; 8]);
    let steps = 30;
    let mut t = Trainer::new(
        Arc::clone(&bank),
        config(Generator::Flow, steps),
        Device::Cpu,
    )?;
    let before = probe(&t)?;
    let mut loader = t.loader(1, 2);
    for _ in 0..steps {
        t.train_step(&loader.next_batch()?)?;
    }
    let after = probe(&t)?;
    assert!(
        after.is_finite() && after < before,
        "loss {before} → {after}"
    );
    Ok(())
}
