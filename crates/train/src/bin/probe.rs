//! Test probe of `ssp-train` (used by the crate's integration tests; not installed):
//! `ssp-train-probe train RECIPE OUT [--resume]` runs a MagicPoint recipe quietly and prints
//! `start STEP` and `done STEP`; `ssp-train-probe preview OUT` writes Synthetic Shapes previews.
use std::path::PathBuf;

fn main() {
    let args: Vec<String> = std::env::args().collect();
    let code = match run(&args) {
        Ok(()) => 0,
        Err(e) => {
            eprintln!("error: {e}");
            1
        }
    };
    std::process::exit(code);
}

fn run(args: &[String]) -> ssp_train::Result<()> {
    match args.get(1).map(String::as_str) {
        Some("train") if args.len() >= 4 => {
            let (recipe, hash) = ssp_train::recipe::Recipe::load(std::path::Path::new(&args[2]))?;
            let opts = ssp_train::runner::RunOptions {
                out: PathBuf::from(&args[3]),
                resume: args.iter().any(|a| a == "--resume"),
                quiet: true,
                threads: Some(1),
                ..Default::default()
            };
            let ckpt = opts.out.join(ssp_train::runner::CHECKPOINT_FILE);
            let start = if opts.resume && ckpt.exists() {
                ssp_train::checkpoint::load(&ckpt)?.state.step
            } else {
                0
            };
            println!("start {start}");
            let s = ssp_train::magicpoint::train(&recipe, &hash, &opts)?;
            println!("done {}", s.step);
            Ok(())
        }
        Some("preview") if args.len() >= 3 => {
            let p = ssp_train::data::ShapesParams::default();
            let v = ssp_train::data::shapes_preview(std::path::Path::new(&args[2]), &p, 0, 2, 3)?;
            println!("{} files", v.len());
            Ok(())
        }
        _ => Err(ssp_train::TrainError::InvalidConfig {
            name: "arguments",
            value: args.join(" "),
            reason: "usage: ssp-train-probe train RECIPE OUT [--resume] | preview OUT".into(),
        }),
    }
}
