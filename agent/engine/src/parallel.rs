//! Running independent jobs on a few scoped threads, results in job order.

/// Runs `job` over `jobs` on up to `threads` threads (`name-0`, `name-1`, ...), in contiguous
/// chunks, each result in its job's slot, so the outcome does not depend on scheduling; `job`
/// is told how many threads it may use itself (the cores not taken by parallel jobs). With one
/// worker the jobs run here. A thread that cannot be started leaves its jobs to this thread.
pub(crate) fn map_chunked<J: Sync, R: Send>(
    jobs: &[J],
    threads: usize,
    name: &str,
    job: impl Fn(&J, usize) -> R + Sync,
) -> Vec<R> {
    if jobs.is_empty() {
        return Vec::new();
    }
    let workers = threads.clamp(1, jobs.len());
    let inner = (threads / workers).max(1);
    if workers == 1 {
        return jobs.iter().map(|j| job(j, inner)).collect();
    }
    let chunk = jobs.len().div_ceil(workers);
    let mut slots: Vec<Option<R>> = (0..jobs.len()).map(|_| None).collect();
    std::thread::scope(|scope| {
        for (k, (out, todo)) in slots.chunks_mut(chunk).zip(jobs.chunks(chunk)).enumerate() {
            let job = &job;
            let run = move || {
                for (slot, j) in out.iter_mut().zip(todo) {
                    *slot = Some(job(j, inner));
                }
            };
            if std::thread::Builder::new()
                .name(format!("{name}-{k}"))
                .spawn_scoped(scope, run)
                .is_err()
            {
                tracing::warn!(
                    name,
                    "could not start a worker thread; running its jobs here"
                );
            }
        }
    });
    slots
        .into_iter()
        .zip(jobs)
        .map(|(slot, j)| slot.unwrap_or_else(|| job(j, threads)))
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn results_come_back_in_job_order_whatever_the_threads() {
        let jobs: Vec<u64> = (0..17).collect();
        let expected: Vec<u64> = jobs.iter().map(|j| j * j).collect();
        for threads in [0, 1, 2, 3, 16, 40] {
            assert_eq!(map_chunked(&jobs, threads, "t", |j, _| j * j), expected);
        }
        assert!(map_chunked(&[] as &[u64], 2, "t", |j, _| *j).is_empty());
    }

    #[test]
    fn each_job_gets_the_cores_left_over() {
        // 2 jobs on 4 threads: each may use 2; 5 jobs on 4 threads: 1 each.
        assert_eq!(map_chunked(&[0u8; 2], 4, "t", |_, inner| inner), vec![2, 2]);
        assert_eq!(map_chunked(&[0u8; 5], 4, "t", |_, inner| inner), vec![1; 5]);
    }
}
