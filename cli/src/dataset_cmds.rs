//! `dataset`: generate one shard of labelled volumes (see `neural_model::dataset`).

use crate::shared::failure::{Result, bad_argument};
use crate::shared::progress::Ui;
use clap::Args;
use neural_model::dataset::{DatasetSpec, generate_shard, write_shard};
use std::path::PathBuf;
use std::time::Instant;

#[derive(Args)]
pub struct DatasetArgs {
    /// Cube sizes, comma-separated powers of two (training: 1,2,4; evaluation: 8,16).
    #[arg(long, default_value = "1,2,4")]
    sizes: String,
    /// Volumes per size, over all shards.
    #[arg(long)]
    volumes: usize,
    /// Queries (illumination direction and entry point) per volume.
    #[arg(long)]
    queries_per_volume: usize,
    /// Seed: the same seed gives the same data on any machine and thread count.
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// This job's part, `i/n` (volumes with index ≡ i mod n), for cluster job arrays.
    #[arg(long, default_value = "0/1")]
    shard: String,
    /// Dataset folder; the shard goes into `shard-III-of-NNN/` inside it.
    #[arg(long)]
    out: PathBuf,
}

fn parse_list(text: &str) -> Result<Vec<usize>> {
    text.split(',')
        .map(|s| s.trim().parse::<usize>())
        .collect::<Result<_, _>>()
        .map_err(|_| bad_argument(format!("sizes '{text}' are not comma-separated integers")))
}

fn parse_shard(text: &str) -> Result<(usize, usize)> {
    let bad = || bad_argument(format!("shard '{text}' is not i/n"));
    let (i, n) = text.split_once('/').ok_or_else(bad)?;
    Ok((
        i.trim().parse().map_err(|_| bad())?,
        n.trim().parse().map_err(|_| bad())?,
    ))
}

pub fn dataset(args: DatasetArgs, ui: &Ui) -> Result<()> {
    let start = Instant::now();
    let spec = DatasetSpec {
        sizes: parse_list(&args.sizes)?,
        volumes: args.volumes,
        queries_per_volume: args.queries_per_volume,
        seed: args.seed,
    };
    let shard = parse_shard(&args.shard)?;
    spec.validate(shard)?;
    let in_shard = (shard.0..spec.volumes).step_by(shard.1).count();
    let bar = ui.bar((in_shard * spec.sizes.len()) as u64, "labelling volumes");
    let blocks = generate_shard(&spec, shard, &|n| bar.inc(n))?;
    bar.finish_and_clear();
    let dir = write_shard(&args.out, &spec, shard, &blocks)?;
    ui.say(format!(
        "wrote {} ({} volumes × {} sizes × {} queries, {:.1} s)",
        dir.display(),
        in_shard,
        spec.sizes.len(),
        spec.queries_per_volume,
        start.elapsed().as_secs_f64()
    ));
    Ok(())
}
