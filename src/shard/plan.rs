//! Which reduction blocks a shard runs: the cut of the ensemble's blocks into K contiguous
//! ranges, the `--shard I/K` and `--shard auto` spellings, and the environment of Slurm array
//! tasks and Kubernetes indexed jobs (`docs/distributed.md`). No I/O beyond reading variables
//! through the caller's lookup.

use std::ops::Range;

use crate::error::InputError;

/// Shard `index` of `count` and the reduction blocks it covers.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct ShardPlan {
    /// I, 0-based.
    pub index: usize,
    /// K.
    pub count: usize,
    /// Its blocks: a contiguous range.
    pub blocks: Range<usize>,
}

/// Shard `index` of `count` over `n_blocks` blocks: blocks ⌊i·B/K⌋ … ⌊(i+1)·B/K⌋ − 1, so the K
/// ranges are contiguous, in order, cover every block exactly once and differ in length by at
/// most one.
///
/// # Panics
/// If `index >= count` or `count > n_blocks` (see [`ShardPlan::new`] for the checked form).
pub fn shard_blocks(index: usize, count: usize, n_blocks: usize) -> Range<usize> {
    assert!(
        index < count && count <= n_blocks,
        "shard {index}/{count} of {n_blocks} blocks"
    );
    let at = |i: usize| (i as u128 * n_blocks as u128 / count as u128) as usize;
    at(index)..at(index + 1)
}

/// What `--shard` says before the block count is known.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct ShardSpec {
    /// I.
    pub index: usize,
    /// K.
    pub count: usize,
}

impl ShardPlan {
    /// Shard `spec` of an ensemble of `n_blocks` reduction blocks; `key` names the flag in the
    /// error.
    ///
    /// # Errors
    /// K = 0, I ≥ K, or K above the number of blocks (a shard is at least one whole block).
    pub fn new(spec: ShardSpec, n_blocks: usize, key: &str) -> Result<ShardPlan, InputError> {
        let ShardSpec { index, count } = spec;
        if count == 0 || index >= count {
            return Err(InputError::at(
                key,
                format!("shard {index}/{count}: the index must be 0 … K − 1 and K at least 1"),
            ));
        }
        if count > n_blocks {
            return Err(InputError::at(
                key,
                format!(
                    "{count} shards, but the ensemble has only {n_blocks} reduction block(s) of \
                     256 runs: use at most {n_blocks} shards (or more runs)"
                ),
            ));
        }
        Ok(ShardPlan {
            index,
            count,
            blocks: shard_blocks(index, count, n_blocks),
        })
    }

    /// The `"shard"` value of `truthsim.run_config`: `{"index": I, "count": K, "blocks":
    /// [first, last]}` (blocks inclusive).
    pub fn to_json(&self) -> String {
        serde_json::json!({
            "index": self.index,
            "count": self.count,
            "blocks": [self.blocks.start, self.blocks.end - 1],
        })
        .to_string()
    }

    /// Reads the `"shard"` value back.
    ///
    /// # Errors
    /// Anything but the form [`to_json`](Self::to_json) writes, with I < K and first ≤ last.
    pub fn from_json(text: &str) -> Result<ShardPlan, String> {
        #[derive(serde::Deserialize)]
        #[serde(deny_unknown_fields)]
        struct Raw {
            index: usize,
            count: usize,
            blocks: [usize; 2],
        }
        let r: Raw = serde_json::from_str(text).map_err(|e| {
            format!("is not {{\"index\", \"count\", \"blocks\": [first, last]}}: {e}")
        })?;
        if r.index >= r.count || r.blocks[0] > r.blocks[1] {
            return Err(format!("is not a valid shard: {text}"));
        }
        Ok(ShardPlan {
            index: r.index,
            count: r.count,
            blocks: r.blocks[0]..r.blocks[1] + 1,
        })
    }
}

/// What `--shard` was given.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ShardArg {
    /// `I/K`.
    Fixed(ShardSpec),
    /// `auto`: from the environment.
    Auto,
}

/// Parses `--shard I/K` or `--shard auto`.
///
/// # Errors
/// Anything else, with the reason.
pub fn parse_shard_arg(text: &str) -> Result<ShardArg, String> {
    if text == "auto" {
        return Ok(ShardArg::Auto);
    }
    let bad = || format!("`{text}` is not I/K (e.g. 0/4, 0-based) or `auto`");
    let (i, k) = text.split_once('/').ok_or_else(bad)?;
    let index = i.trim().parse::<usize>().map_err(|_| bad())?;
    let count = k.trim().parse::<usize>().map_err(|_| bad())?;
    Ok(ShardArg::Fixed(ShardSpec { index, count }))
}

/// I and K of `--shard auto` from the environment (`var` looks a variable up):
///
/// - a Slurm array task: I = `SLURM_ARRAY_TASK_ID` − `SLURM_ARRAY_TASK_MIN` (0 when unset), K
///   from `SLURM_ARRAY_TASK_MAX` (K = max − min + 1) or `SLURM_ARRAY_TASK_COUNT`; with
///   `--shards K` (`shards`), K is that and I = `SLURM_ARRAY_TASK_ID` (a resubmitted index);
/// - a Kubernetes indexed job: I = `JOB_COMPLETION_INDEX`, K = `--shards K` (required).
///
/// # Errors
/// Neither environment, a variable that is not a number, an array with a step other than 1,
/// an indexed job without `--shards`.
pub fn shard_from_env(
    var: &dyn Fn(&str) -> Option<String>,
    shards: Option<usize>,
) -> Result<ShardSpec, InputError> {
    let key = "--shard auto";
    let num = |name: &str| -> Result<Option<usize>, InputError> {
        match var(name) {
            None => Ok(None),
            Some(v) => v.trim().parse::<usize>().map(Some).map_err(|_| {
                InputError::at(key, format!("{name} = `{v}` is not a non-negative integer"))
            }),
        }
    };
    if let Some(id) = num("SLURM_ARRAY_TASK_ID")? {
        if let Some(count) = shards {
            return Ok(ShardSpec { index: id, count });
        }
        if let Some(step) = num("SLURM_ARRAY_TASK_STEP")?
            && step != 1
        {
            return Err(InputError::at(
                key,
                format!(
                    "the Slurm array has step {step}: its tasks are not shards 0 … K − 1; \
                     give --shards K (or --shard I/K)"
                ),
            ));
        }
        let min = num("SLURM_ARRAY_TASK_MIN")?.unwrap_or(0);
        let count = match (num("SLURM_ARRAY_TASK_MAX")?, num("SLURM_ARRAY_TASK_COUNT")?) {
            (Some(max), _) if max >= min => max - min + 1,
            (_, Some(c)) => c,
            _ => {
                return Err(InputError::at(
                    key,
                    "SLURM_ARRAY_TASK_ID is set but neither SLURM_ARRAY_TASK_MAX nor \
                     SLURM_ARRAY_TASK_COUNT: the number of shards is unknown; give --shards K",
                ));
            }
        };
        if id < min {
            return Err(InputError::at(
                key,
                format!("SLURM_ARRAY_TASK_ID = {id} is below SLURM_ARRAY_TASK_MIN = {min}"),
            ));
        }
        return Ok(ShardSpec {
            index: id - min,
            count,
        });
    }
    if let Some(index) = num("JOB_COMPLETION_INDEX")? {
        let count = shards.ok_or_else(|| {
            InputError::at(
                key,
                "JOB_COMPLETION_INDEX (a Kubernetes indexed job) gives the index but not the \
                 number of shards: give --shards K (the job's completions)",
            )
        })?;
        return Ok(ShardSpec { index, count });
    }
    Err(InputError::at(
        key,
        "neither a Slurm array task (SLURM_ARRAY_TASK_ID) nor a Kubernetes indexed job \
         (JOB_COMPLETION_INDEX) is in the environment: give --shard I/K",
    ))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn ranges_cover_every_block_once_in_order() {
        for nb in 1..60 {
            for k in 1..=nb {
                let mut next = 0;
                for i in 0..k {
                    let r = shard_blocks(i, k, nb);
                    assert_eq!(r.start, next);
                    assert!(!r.is_empty());
                    assert!(r.len() == nb / k || r.len() == nb / k + 1);
                    next = r.end;
                }
                assert_eq!(next, nb);
            }
        }
    }

    #[test]
    fn shard_json_round_trips() {
        let p = ShardPlan::new(ShardSpec { index: 2, count: 7 }, 8, "--shard").unwrap();
        assert_eq!(p.blocks, 2..3);
        assert_eq!(ShardPlan::from_json(&p.to_json()).unwrap(), p);
        assert!(ShardPlan::new(ShardSpec { index: 0, count: 9 }, 8, "--shard").is_err());
        assert!(ShardPlan::new(ShardSpec { index: 3, count: 3 }, 8, "--shard").is_err());
    }

    #[test]
    fn shard_args_and_environments() {
        assert_eq!(parse_shard_arg("auto"), Ok(ShardArg::Auto));
        assert_eq!(
            parse_shard_arg("3/7"),
            Ok(ShardArg::Fixed(ShardSpec { index: 3, count: 7 }))
        );
        assert!(parse_shard_arg("3").is_err());
        assert!(parse_shard_arg("-1/2").is_err());
        let env = |pairs: &'static [(&'static str, &'static str)]| {
            move |k: &str| {
                pairs
                    .iter()
                    .find(|(n, _)| *n == k)
                    .map(|(_, v)| v.to_string())
            }
        };
        let slurm = env(&[
            ("SLURM_ARRAY_TASK_ID", "5"),
            ("SLURM_ARRAY_TASK_MIN", "2"),
            ("SLURM_ARRAY_TASK_MAX", "9"),
        ]);
        assert_eq!(
            shard_from_env(&slurm, None).unwrap(),
            ShardSpec { index: 3, count: 8 }
        );
        assert_eq!(
            shard_from_env(&slurm, Some(10)).unwrap(),
            ShardSpec {
                index: 5,
                count: 10
            }
        );
        let count = env(&[
            ("SLURM_ARRAY_TASK_ID", "1"),
            ("SLURM_ARRAY_TASK_COUNT", "4"),
        ]);
        assert_eq!(
            shard_from_env(&count, None).unwrap(),
            ShardSpec { index: 1, count: 4 }
        );
        let k8s = env(&[("JOB_COMPLETION_INDEX", "4")]);
        assert!(shard_from_env(&k8s, None).is_err());
        assert_eq!(
            shard_from_env(&k8s, Some(6)).unwrap(),
            ShardSpec { index: 4, count: 6 }
        );
        let none = env(&[]);
        let e = shard_from_env(&none, Some(3)).unwrap_err();
        assert!(e.reason.contains("--shard I/K"), "{e}");
        let bad = env(&[("SLURM_ARRAY_TASK_ID", "x")]);
        assert!(shard_from_env(&bad, None).is_err());
    }
}
