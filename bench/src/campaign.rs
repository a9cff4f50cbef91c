//! `bench campaign`: Monte-Carlo sweep of leak sizes x controllers x seeds (being written).

use std::path::PathBuf;

/// Campaign settings.
#[derive(Clone, Debug)]
pub struct CampaignOptions {
    pub out_dir: PathBuf,
    /// Seeds per (controller, leak size) cell.
    pub seeds: u64,
    /// Leak-free simulated hours per controller.
    pub leak_free_hours: f64,
    /// Threads (0 = all cores).
    pub threads: usize,
    pub calibration: Option<PathBuf>,
}

/// Run the campaign, write OUT/campaign.md and OUT/campaign.csv; returns the Markdown table.
pub fn run_campaign(opts: &CampaignOptions) -> anyhow::Result<String> {
    let _ = opts;
    anyhow::bail!("bench campaign: being written")
}
