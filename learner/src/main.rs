//! `learner`: the pointseek learner process and its tools.

use anyhow::Result;
use clap::{Parser, Subcommand};
use common::config::ConfigArgs;

#[derive(Parser)]
#[command(name = "learner", version = learner::VERSION_LINE, about = "pointseek learner: Rainbow updates, checkpoints, weight broadcast")]
struct Cli {
    /// Log format: text (default) or json.
    #[arg(long, global = true)]
    log_format: Option<common::logging::LogFormat>,
    #[command(subcommand)]
    cmd: Cmd,
}

#[derive(Subcommand)]
enum Cmd {
    /// Print the tch/libtorch versions, the threads libtorch uses and whether CUDA is usable.
    Info {
        /// Print one JSON object.
        #[arg(long)]
        json: bool,
    },
    /// Resolve a config (preset → file → --set) and validate it.
    Config {
        #[command(flatten)]
        config: ConfigArgs,
        /// Print the resolved config as TOML.
        #[arg(long)]
        print: bool,
    },
}

fn main() -> Result<()> {
    let cli = Cli::parse();
    common::logging::init(cli.log_format);
    match cli.cmd {
        Cmd::Info { json } => {
            let info = learner::TorchInfo::probe();
            if json {
                println!("{}", serde_json::to_string_pretty(&info)?);
            } else {
                println!("{info}");
            }
        }
        Cmd::Config { config, print } => {
            let cfg = config.resolve()?;
            if print {
                print!("{}", cfg.to_toml());
            } else {
                println!("config ok (preset {}, network {})", cfg.preset, cfg.network.name);
            }
        }
    }
    Ok(())
}
