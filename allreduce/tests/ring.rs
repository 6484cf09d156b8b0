//! Rings of several ranks in one process, over real loopback gRPC streams.

use allreduce::loopback::{LocalPeer, LocalRanks, local_ring};
use allreduce::{Ring, RingError, RingOptions, WireDtype};

fn options(piece_bytes: usize) -> RingOptions {
    RingOptions {
        piece_bytes,
        ..RingOptions::default()
    }
}

/// Rank r's buffer: values that differ per rank and are not exactly representable sums.
fn buffer(rank: usize, len: usize) -> Vec<f32> {
    (0..len)
        .map(|i| ((i * 7 + rank * 13) % 101) as f32 * 0.137 - 3.1 + rank as f32 * 1e-3)
        .collect()
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn ranks_agree_bit_for_bit_on_the_mean() {
    for (world, len, piece) in [
        (2, 1000, 64),
        (3, 1001, 40),
        (4, 10, 4),
        (3, 2, 8),
        (2, 0, 8),
    ] {
        let rings = local_ring(world, &options(piece)).await.unwrap();
        assert_ranks_agree_on_the_mean(rings, len, F32_TOLERANCE).await;
    }
}

/// How far an f32 ring's mean may be from the exact one, relative to the largest value.
const F32_TOLERANCE: f64 = 1e-6;

/// A half-width wire rounds each partial sum and the mean: every rank still ends with the same
/// bits, within `world` roundings of the exact mean (bf16 keeps 8 bits of mantissa, f16 11).
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn half_width_wires_agree_bit_for_bit_within_their_rounding() {
    for (dtype, bits) in [(WireDtype::Bf16, 8), (WireDtype::F16, 11)] {
        let options = RingOptions {
            piece_bytes: 64,
            wire_dtype: dtype,
            ..RingOptions::default()
        };
        let world = 3;
        let rings = local_ring(world, &options).await.unwrap();
        let tolerance = world as f64 * 2f64.powi(-bits);
        assert_ranks_agree_on_the_mean(rings, 1001, tolerance).await;
    }
}

/// Three all-reduces of [`buffer`]s of `len` values (rank r's shifted by the round) over one
/// connection of `rings`: every rank's mean is the same bits, and within `tolerance` times
/// the largest of the ranks' values of the exact mean.
async fn assert_ranks_agree_on_the_mean(rings: Vec<Ring>, len: usize, tolerance: f64) {
    let world = rings.len();
    let tasks: Vec<_> = rings
        .into_iter()
        .map(|mut ring| {
            tokio::spawn(async move {
                let mut results = Vec::new();
                for round in 0..3 {
                    let mut data = buffer(ring.rank() + round, len);
                    ring.all_reduce_mean(&mut data).await.unwrap();
                    results.push(data);
                }
                results
            })
        })
        .collect();
    let mut per_rank = Vec::new();
    for t in tasks {
        per_rank.push(t.await.unwrap());
    }
    for round in 0..3 {
        let reference = &per_rank[0][round];
        for other in &per_rank[1..] {
            let bits = |v: &Vec<f32>| v.iter().map(|x| x.to_bits()).collect::<Vec<_>>();
            assert_eq!(
                bits(reference),
                bits(&other[round]),
                "world {world} len {len}"
            );
        }
        for (i, &got) in reference.iter().enumerate() {
            let values: Vec<f64> = (0..world)
                .map(|r| buffer(r + round, len)[i] as f64)
                .collect();
            let mean = values.iter().sum::<f64>() / world as f64;
            let largest = values.iter().fold(0f64, |m, v| m.max(v.abs()));
            assert!(
                (got as f64 - mean).abs() <= tolerance * largest,
                "index {i}: {got} vs {mean}"
            );
        }
    }
}

/// Rank 1 dies mid-run: ranks 0 and 2 fail their all-reduce, abandon their rings and keep
/// their Peer servers; with a replacement rank 1 on a new server they form a ring of a new
/// run that averages as the first one did.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn survivors_and_a_replacement_re_form_the_ring() {
    let mut ranks = LocalRanks::start(3).unwrap();
    let mut rings = ranks.connect("run.0", &options(40)).await.unwrap();
    let dead = rings.remove(1);
    drop(dead);
    let failing: Vec<_> = rings
        .into_iter()
        .map(|mut ring| tokio::spawn(async move { ring.all_reduce_mean(&mut [1.0; 100]).await }))
        .collect();
    for task in failing {
        let error = task.await.unwrap().unwrap_err();
        assert!(
            matches!(
                error,
                RingError::Closed { .. } | RingError::Receive { .. } | RingError::Send { .. }
            ),
            "{error}"
        );
    }
    ranks.peers[1] = LocalPeer::start(&ranks.token).unwrap();
    let rings = ranks.connect("run.1", &options(40)).await.unwrap();
    assert_ranks_agree_on_the_mean(rings, 1001, F32_TOLERANCE).await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_length_mismatch_is_refused() {
    let mut rings = local_ring(2, &options(1024)).await.unwrap();
    let mut second = rings.pop().unwrap();
    let mut first = rings.pop().unwrap();
    let a = tokio::spawn(async move { first.all_reduce_mean(&mut vec![1.0; 100]).await });
    let b = tokio::spawn(async move { second.all_reduce_mean(&mut vec![1.0; 102]).await });
    let (a, b) = (a.await.unwrap(), b.await.unwrap());
    for result in [a, b] {
        let error = result.unwrap_err();
        assert!(matches!(error, RingError::Size { .. }), "{error}");
        assert!(error.to_string().contains("same length"), "{error}");
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn non_finite_means_fail_everywhere() {
    let rings = local_ring(3, &options(16)).await.unwrap();
    let tasks: Vec<_> = rings
        .into_iter()
        .map(|mut ring| {
            tokio::spawn(async move {
                let mut data = vec![1.0f32; 50];
                if ring.rank() == 1 {
                    data[17] = f32::NAN;
                }
                ring.all_reduce_mean(&mut data).await
            })
        })
        .collect();
    for t in tasks {
        let error = t.await.unwrap().unwrap_err();
        assert_eq!(
            error.to_string(),
            "the averaged buffer has 1 non-finite values (first at index 17); it is not applied"
        );
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_stalled_rank_is_named_when_the_read_deadline_passes() {
    let options = RingOptions {
        read_timeout: std::time::Duration::from_millis(300),
        ..options(64)
    };
    let mut rings = local_ring(3, &options).await.unwrap();
    // Rank 2 never joins the all-reduce: rank 0 waits for it, rank 1 for rank 0's partial
    // sums, which need rank 2's.
    let stalled = rings.pop().unwrap();
    let started = std::time::Instant::now();
    let tasks: Vec<_> = rings
        .into_iter()
        .map(|mut ring| {
            tokio::spawn(async move {
                let result = ring.all_reduce_mean(&mut [1.0; 100]).await;
                // Kept until every rank has failed: a rank that leaves is another error.
                (ring, result)
            })
        })
        .collect();
    let mut kept = Vec::new();
    for (rank, task) in tasks.into_iter().enumerate() {
        let (ring, result) = task.await.unwrap();
        kept.push(ring);
        let error = result.unwrap_err();
        let prev = (rank + 2) % 3;
        let RingError::ReadTimeout {
            rank: named,
            ref address,
            ..
        } = error
        else {
            panic!("rank {rank}: {error}")
        };
        assert_eq!(named, prev, "{error}");
        assert!(address.starts_with("127.0.0.1:"), "{error}");
        let message = error.to_string();
        assert!(
            message.starts_with(&format!("the previous rank {prev} at 127.0.0.1:")),
            "{message}"
        );
        assert!(message.contains("sent nothing for 0 s"), "{message}");
    }
    assert!(started.elapsed() < std::time::Duration::from_secs(5));
    drop(stalled);
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_rank_that_leaves_is_named_at_once() {
    let mut rings = local_ring(2, &options(64)).await.unwrap();
    drop(rings.pop());
    let error = rings[0].all_reduce_mean(&mut [1.0; 100]).await.unwrap_err();
    // In a ring of two, rank 1 is both the next and the previous rank: whichever stream
    // notices first names it.
    assert!(
        matches!(
            error,
            RingError::Closed { rank: 1, .. }
                | RingError::Receive { rank: 1, .. }
                | RingError::Send { rank: 1, .. }
        ),
        "{error}"
    );
    assert!(
        error.to_string().contains("rank 1 at 127.0.0.1:"),
        "{error}"
    );
}
