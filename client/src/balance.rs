//! Client-side balancing: the endpoint pool, the picker and the retry loop.
//!
//! Every endpoint (a URL given, or an address a `dns://` name resolved to) is a member of one
//! [`Pool`]. A call takes the member with the fewest calls in flight, ties going round-robin.
//! A member that fails at the transport level or answers `UNAVAILABLE` is ejected: calls skip
//! it (unless every member is ejected) until its ejection period is over and a health probe
//! finds it serving again; the period doubles with each failure in a row, up to a cap.
//! [`call`] runs one idempotent call: on `UNAVAILABLE`, `RESOURCE_EXHAUSTED` or a transport
//! error it tries again on a member it has not tried yet, each try bounded by what is left of
//! the caller's deadline.
//!
//! Nothing here knows of tonic channels: the pool is generic over what it hands out, so the
//! picker and the retry loop are tested without a network.

use std::error::Error as _;
use std::future::Future;
use std::sync::{Arc, Mutex, MutexGuard, PoisonError};
use std::time::{Duration, Instant};

use tonic::{Code, Status};

/// Per-endpoint counters, so that tests, benches and logs can see the spread.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct EndpointStats {
    /// The endpoint's URL (`http://10.0.0.7:50051`; one per address a `dns://` name resolved
    /// to).
    pub endpoint: String,
    /// Tries sent to it; a retried call counts once on every endpoint it tried.
    pub calls: u64,
    /// Tries that failed through the endpoint: transport errors, `UNAVAILABLE`,
    /// `RESOURCE_EXHAUSTED`. An error answer about the request (`INVALID_ARGUMENT`, …) is not
    /// the endpoint's failure.
    pub failures: u64,
    /// Calls and open streams on it now.
    pub in_flight: usize,
    /// Whether calls skip it now (ejected, waiting for its period to end and a probe to pass).
    pub ejected: bool,
}

/// How long an ejected member is left alone: `base` after its first failure in a row,
/// doubling with each further one, never more than `max`.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Ejection {
    /// Period after the first failure.
    pub base: Duration,
    /// Longest period.
    pub max: Duration,
}

impl Ejection {
    /// The period after `failures` failures in a row (at least one).
    fn period(self, failures: u32) -> Duration {
        let doublings = failures.saturating_sub(1).min(31);
        self.base.saturating_mul(1 << doublings).min(self.max)
    }
}

/// What a finished try says about the member it ran on.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Verdict {
    /// It answered (an error about the request included): it works.
    Answered,
    /// It is overloaded (`RESOURCE_EXHAUSTED`): a failure, but no reason to eject it.
    Busy,
    /// It is down, draining or unreachable: eject it.
    Down,
}

/// One endpoint and its counters.
#[derive(Debug)]
struct Member<C> {
    id: u64,
    endpoint: String,
    channel: C,
    in_flight: usize,
    calls: u64,
    failures: u64,
    /// `Down` verdicts and failed probes in a row.
    down_in_a_row: u32,
    /// Set while ejected: when the period ends and a probe may readmit it.
    ejected_until: Option<Instant>,
    /// A probe of it is running.
    probing: bool,
}

/// The endpoints of one client, with their counters and ejections.
#[derive(Debug)]
pub struct Pool<C> {
    members: Vec<Member<C>>,
    /// Where the round-robin among equally loaded members starts next.
    cursor: usize,
    next_id: u64,
    ejection: Ejection,
}

/// Locks a pool; a panic elsewhere while it was held leaves counters that are still usable.
pub fn lock<C>(pool: &Mutex<Pool<C>>) -> MutexGuard<'_, Pool<C>> {
    pool.lock().unwrap_or_else(PoisonError::into_inner)
}

impl<C: Clone> Pool<C> {
    /// An empty pool.
    #[must_use]
    pub fn new(ejection: Ejection) -> Self {
        Self {
            members: Vec::new(),
            cursor: 0,
            next_id: 0,
            ejection,
        }
    }

    /// Adds an endpoint; `ejected_at` ejects it from then on (it failed to connect).
    pub fn insert(&mut self, endpoint: String, channel: C, ejected_at: Option<Instant>) {
        let down_in_a_row = u32::from(ejected_at.is_some());
        self.members.push(Member {
            id: self.next_id,
            endpoint,
            channel,
            in_flight: 0,
            calls: 0,
            failures: 0,
            down_in_a_row,
            ejected_until: ejected_at.map(|t| t + self.ejection.period(down_in_a_row)),
            probing: false,
        });
        self.next_id += 1;
    }

    /// Makes the pool's endpoints `endpoints` (a new resolution of its names): members still
    /// listed keep their counters and ejections, new ones are added through `make`, the rest
    /// are dropped (their calls in flight finish on the channel they hold).
    pub fn update(&mut self, endpoints: &[String], mut make: impl FnMut(&str) -> Option<C>) {
        self.members.retain(|m| endpoints.contains(&m.endpoint));
        for endpoint in endpoints {
            if self.members.iter().all(|m| &m.endpoint != endpoint)
                && let Some(channel) = make(endpoint)
            {
                self.insert(endpoint.clone(), channel, None);
            }
        }
    }

    /// Takes a member for one try and counts it in flight: among those not in `tried`, one not
    /// ejected with the fewest calls in flight, ties round-robin. When every member is ejected,
    /// the first try of a call still goes to the one whose period ends first (a client with
    /// nothing better keeps trying); a retry does not. `None`: nothing left to try.
    pub fn pick(&mut self, tried: &[u64]) -> Option<(u64, C)> {
        let n = self.members.len();
        let healthy = (0..n)
            .map(|k| (self.cursor + k) % n)
            .filter(|&i| {
                let m = &self.members[i];
                m.ejected_until.is_none() && !tried.contains(&m.id)
            })
            .min_by_key(|&i| self.members[i].in_flight);
        let chosen = healthy.or_else(|| {
            if tried.is_empty() {
                (0..n).min_by_key(|&i| self.members[i].ejected_until)
            } else {
                None
            }
        })?;
        self.cursor = (chosen + 1) % n;
        let m = &mut self.members[chosen];
        m.in_flight += 1;
        m.calls += 1;
        Some((m.id, m.channel.clone()))
    }

    /// Ends one try on member `id`, recording `verdict` (none: the try was abandoned, which
    /// says nothing about the member).
    pub fn release(&mut self, id: u64, verdict: Option<Verdict>, now: Instant) {
        let ejection = self.ejection;
        let Some(m) = self.members.iter_mut().find(|m| m.id == id) else {
            return; // Dropped by a new resolution while the try ran.
        };
        m.in_flight = m.in_flight.saturating_sub(1);
        match verdict {
            // An answer does not readmit an ejected member: a draining server finishes its
            // old calls while it refuses new ones. Only a probe readmits.
            Some(Verdict::Answered) if m.ejected_until.is_none() => m.down_in_a_row = 0,
            None | Some(Verdict::Answered) => {}
            Some(Verdict::Busy) => m.failures += 1,
            Some(Verdict::Down) => {
                m.failures += 1;
                // Calls that were in flight together fail together: they count as one failure
                // in a row, not as many.
                if m.ejected_until.is_none() {
                    m.down_in_a_row += 1;
                    m.ejected_until = Some(now + ejection.period(m.down_in_a_row));
                }
            }
        }
    }

    /// The ejected members whose period is over and that no probe is checking yet; marks
    /// them as being probed. Each probe must end in [`Pool::probed`].
    pub fn due_probes(&mut self, now: Instant) -> Vec<(u64, C)> {
        self.members
            .iter_mut()
            .filter(|m| !m.probing && m.ejected_until.is_some_and(|t| t <= now))
            .map(|m| {
                m.probing = true;
                (m.id, m.channel.clone())
            })
            .collect()
    }

    /// Records a probe of member `id`: serving readmits it; anything else ejects it for a
    /// longer period.
    pub fn probed(&mut self, id: u64, serving: bool, now: Instant) {
        let ejection = self.ejection;
        let Some(m) = self.members.iter_mut().find(|m| m.id == id) else {
            return;
        };
        m.probing = false;
        if serving {
            m.down_in_a_row = 0;
            m.ejected_until = None;
        } else {
            m.down_in_a_row = m.down_in_a_row.saturating_add(1);
            m.ejected_until = Some(now + ejection.period(m.down_in_a_row));
        }
    }

    /// The counters of every member, sorted by endpoint.
    #[must_use]
    pub fn stats(&self) -> Vec<EndpointStats> {
        let mut stats: Vec<_> = self
            .members
            .iter()
            .map(|m| EndpointStats {
                endpoint: m.endpoint.clone(),
                calls: m.calls,
                failures: m.failures,
                in_flight: m.in_flight,
                ejected: m.ejected_until.is_some(),
            })
            .collect();
        stats.sort_by(|a, b| a.endpoint.cmp(&b.endpoint));
        stats
    }
}

/// One try's hold on a member: counted in flight until dropped, when its verdict is recorded.
#[derive(Debug)]
pub struct Lease<C: Clone> {
    pool: Arc<Mutex<Pool<C>>>,
    id: u64,
    verdict: Option<Verdict>,
}

impl<C: Clone> Lease<C> {
    /// Sets the verdict recorded when the lease ends (a later call replaces it).
    pub fn record(&mut self, verdict: Option<Verdict>) {
        self.verdict = verdict;
    }
}

impl<C: Clone> Drop for Lease<C> {
    fn drop(&mut self) {
        lock(&self.pool).release(self.id, self.verdict, Instant::now());
    }
}

/// What a failed try means: the verdict on the member, and whether another member may be
/// tried.
///
/// A status the server sent (a `grpc-status`) carries no source; one tonic made from a broken
/// or refused connection carries the underlying error as its source. So `UNAVAILABLE` (sent,
/// or a refused connection) and sourced `UNKNOWN`, `INTERNAL` and `CANCELLED` (a reset or
/// closed connection) are the endpoint's failure; `RESOURCE_EXHAUSTED` is its overload; the
/// deadline running out, here or in tonic, ends the call; anything else is an answer.
#[must_use]
pub fn classify(status: &Status) -> (Option<Verdict>, bool) {
    if status.code() == Code::DeadlineExceeded || is_local_timeout(status) {
        return (None, false);
    }
    match status.code() {
        Code::Unavailable => (Some(Verdict::Down), true),
        Code::ResourceExhausted => (Some(Verdict::Busy), true),
        Code::Unknown | Code::Internal | Code::Cancelled if status.source().is_some() => {
            (Some(Verdict::Down), true)
        }
        _ => (Some(Verdict::Answered), false),
    }
}

/// Whether tonic's own deadline enforcement (`TimeoutExpired`) made this status.
pub(crate) fn is_local_timeout(status: &Status) -> bool {
    let mut source = status.source();
    while let Some(err) = source {
        if err.is::<tonic::TimeoutExpired>() {
            return true;
        }
        source = err.source();
    }
    false
}

/// Runs one idempotent call over `pool`: `attempt(channel, remaining)` once per try, on a
/// member not tried before, at most `max_tries` times, while the deadline allows. Each try
/// gets what is left until `deadline` and is cut off when it passes, so the call never ends
/// after `deadline`. Returns the value with the lease of the member that gave it (a stream
/// keeps it while open), or the last try's status.
pub async fn call<C, T, F, Fut>(
    pool: &Arc<Mutex<Pool<C>>>,
    deadline: Instant,
    max_tries: usize,
    mut attempt: F,
) -> Result<(T, Lease<C>), Status>
where
    C: Clone,
    F: FnMut(C, Duration) -> Fut,
    Fut: Future<Output = Result<T, Status>>,
{
    let mut tried = Vec::new();
    let mut last = None;
    while tried.len() < max_tries.max(1) {
        let remaining = deadline.saturating_duration_since(Instant::now());
        if remaining.is_zero() {
            break;
        }
        let Some((id, channel)) = lock(pool).pick(&tried) else {
            break;
        };
        tried.push(id);
        let mut lease = Lease {
            pool: pool.clone(),
            id,
            verdict: None,
        };
        let outcome = tokio::time::timeout_at(deadline.into(), attempt(channel, remaining))
            .await
            .unwrap_or_else(|_| Err(deadline_exceeded(tried.len())));
        match outcome {
            Ok(value) => {
                lease.record(Some(Verdict::Answered));
                return Ok((value, lease));
            }
            Err(status) => {
                let (verdict, retry) = classify(&status);
                lease.record(verdict);
                drop(lease);
                tracing::debug!(try_ = tried.len(), code = ?status.code(), retry, "try failed");
                if !retry {
                    return Err(status);
                }
                last = Some(status);
            }
        }
    }
    Err(last.unwrap_or_else(|| {
        if tried.is_empty() && Instant::now() < deadline {
            Status::unavailable("no endpoint to call: the endpoint list is empty")
        } else {
            deadline_exceeded(tried.len())
        }
    }))
}

fn deadline_exceeded(tries: usize) -> Status {
    Status::deadline_exceeded(format!("the call's deadline passed after {tries} tries"))
}

#[cfg(test)]
mod tests {
    use super::*;

    const EJECTION: Ejection = Ejection {
        base: Duration::from_millis(100),
        max: Duration::from_millis(400),
    };

    /// A pool of `n` members whose channel is their index.
    fn pool(n: usize) -> Pool<usize> {
        let mut pool = Pool::new(EJECTION);
        for i in 0..n {
            pool.insert(format!("http://replica-{i}"), i, None);
        }
        pool
    }

    fn picks(pool: &mut Pool<usize>, k: usize) -> Vec<usize> {
        (0..k)
            .map(|_| pool.pick(&[]).expect("a member").1)
            .collect()
    }

    #[test]
    fn equal_load_goes_round_robin() {
        let mut p = pool(3);
        let got: Vec<_> = (0..6)
            .map(|_| {
                let (id, c) = p.pick(&[]).expect("a member");
                p.release(id, Some(Verdict::Answered), Instant::now());
                c
            })
            .collect();
        assert_eq!(got, [0, 1, 2, 0, 1, 2]);
    }

    #[test]
    fn the_least_loaded_member_is_picked() {
        let mut p = pool(3);
        // Three calls held open spread one on each member.
        assert_eq!(picks(&mut p, 3), [0, 1, 2]);
        // Member 1 finishes: it alone has the fewest in flight, whatever the round-robin says.
        p.release(1, Some(Verdict::Answered), Instant::now());
        assert_eq!(picks(&mut p, 1), [1]);
        p.release(2, Some(Verdict::Answered), Instant::now());
        p.release(0, Some(Verdict::Answered), Instant::now());
        // 0 and 2 tie with none in flight, 1 has one: the tie goes round-robin from after 1.
        assert_eq!(picks(&mut p, 2), [2, 0]);
        let stats = p.stats();
        assert_eq!(
            stats.iter().map(|s| s.in_flight).collect::<Vec<_>>(),
            [1, 1, 1]
        );
        assert_eq!(stats.iter().map(|s| s.calls).collect::<Vec<_>>(), [2, 2, 2]);
    }

    #[test]
    fn a_down_member_is_skipped_until_a_probe_readmits_it() {
        let mut p = pool(3);
        let t0 = Instant::now();
        let (id, _) = p.pick(&[]).expect("a member");
        assert_eq!(id, 0);
        p.release(id, Some(Verdict::Down), t0);
        assert!(p.stats()[0].ejected);
        assert_eq!(p.stats()[0].failures, 1);
        // Skipped while ejected, even with nothing in flight.
        for _ in 0..4 {
            let (id, c) = p.pick(&[]).expect("a member");
            assert_ne!(c, 0);
            p.release(id, Some(Verdict::Answered), t0);
        }
        // No probe before the period ends; one (and only one) after.
        assert!(p.due_probes(t0 + Duration::from_millis(99)).is_empty());
        let due = p.due_probes(t0 + Duration::from_millis(100));
        assert_eq!(due, [(0, 0)]);
        assert!(p.due_probes(t0 + Duration::from_millis(100)).is_empty());
        // A failed probe doubles the period; a passing one readmits.
        let t1 = t0 + Duration::from_millis(100);
        p.probed(0, false, t1);
        assert!(p.due_probes(t1 + Duration::from_millis(199)).is_empty());
        assert_eq!(p.due_probes(t1 + Duration::from_millis(200)).len(), 1);
        p.probed(0, true, t1 + Duration::from_millis(200));
        assert!(!p.stats()[0].ejected);
        let got = picks(&mut p, 3);
        assert!(
            got.contains(&0),
            "readmitted member gets calls again: {got:?}"
        );
    }

    #[test]
    fn ejection_doubles_up_to_the_cap_and_simultaneous_failures_count_once() {
        assert_eq!(EJECTION.period(1), Duration::from_millis(100));
        assert_eq!(EJECTION.period(2), Duration::from_millis(200));
        assert_eq!(EJECTION.period(3), Duration::from_millis(400));
        assert_eq!(EJECTION.period(40), Duration::from_millis(400));
        let mut p = pool(1);
        let t0 = Instant::now();
        let a = p.pick(&[]).expect("a member").0;
        let b = p.pick(&[]).expect("a member").0;
        p.release(a, Some(Verdict::Down), t0);
        p.release(b, Some(Verdict::Down), t0);
        assert_eq!(p.stats()[0].failures, 2);
        // Both failures together are one in a row: the first period, not the second.
        assert_eq!(p.due_probes(t0 + Duration::from_millis(100)).len(), 1);
    }

    #[test]
    fn busy_does_not_eject_and_an_old_answer_does_not_readmit() {
        let mut p = pool(2);
        let t0 = Instant::now();
        // Member 0 sheds a call: a failure, but overload is no reason to eject it.
        let (busy, _) = p.pick(&[]).expect("a member");
        assert_eq!(busy, 0);
        p.release(busy, Some(Verdict::Busy), t0);
        assert_eq!((p.stats()[0].failures, p.stats()[0].ejected), (1, false));
        // Member 1 has a call running when it starts draining and refuses the next one.
        let (old, _) = p.pick(&[]).expect("a member");
        let (other, _) = p.pick(&[]).expect("a member");
        let (refused, _) = p.pick(&[]).expect("a member");
        assert_eq!((old, other, refused), (1, 0, 1));
        p.release(refused, Some(Verdict::Down), t0);
        // The old call then finishes fine: that does not readmit the draining member.
        p.release(old, Some(Verdict::Answered), t0);
        assert!(p.stats()[1].ejected);
        assert_eq!(p.pick(&[]).expect("a member").0, 0);
    }

    #[test]
    fn retries_skip_tried_members_and_all_ejected_falls_back_on_the_first_try() {
        let mut p = pool(3);
        let t0 = Instant::now();
        for id in 0..3 {
            let (got, _) = p.pick(&[]).expect("a member");
            assert_eq!(got, id);
            p.release(
                got,
                Some(Verdict::Down),
                t0 + Duration::from_millis(10 * id),
            );
        }
        // Every member ejected: a first try goes to the one whose period ends first (0)...
        let (first, _) = p.pick(&[]).expect("a member");
        assert_eq!(first, 0);
        // ...but a retry does not go to an ejected member.
        assert_eq!(p.pick(&[first]), None);
        // Among healthy ones, a retry never repeats a member.
        let mut q = pool(2);
        let (a, _) = q.pick(&[]).expect("a member");
        let (b, _) = q.pick(&[a]).expect("the other member");
        assert_ne!(a, b);
        assert_eq!(q.pick(&[a, b]), None);
    }

    #[test]
    fn update_keeps_counters_of_endpoints_still_listed() {
        let mut p = pool(2);
        let (id, _) = p.pick(&[]).expect("a member");
        p.release(id, Some(Verdict::Answered), Instant::now());
        let keep = vec!["http://replica-0".to_owned(), "http://replica-9".to_owned()];
        p.update(&keep, |_| Some(9));
        let stats = p.stats();
        assert_eq!(
            stats
                .iter()
                .map(|s| s.endpoint.as_str())
                .collect::<Vec<_>>(),
            ["http://replica-0", "http://replica-9"]
        );
        assert_eq!(stats[0].calls, 1);
        assert_eq!(stats[1].calls, 0);
        // A try still running on a dropped member ends without effect.
        p.release(1, Some(Verdict::Down), Instant::now());
        assert!(p.stats().iter().all(|s| !s.ejected));
    }

    fn shared(n: usize) -> Arc<Mutex<Pool<usize>>> {
        Arc::new(Mutex::new(pool(n)))
    }

    /// A deadline `ms` milliseconds from now.
    fn soon(ms: u64) -> Instant {
        Instant::now() + Duration::from_millis(ms)
    }

    #[tokio::test]
    async fn a_call_moves_on_after_unavailable_busy_and_transport_errors() {
        let p = shared(4);
        let mut seen = Vec::new();
        let (value, lease) = call(&p, soon(5000), 4, |c, _| {
            seen.push(c);
            let reply = match c {
                0 => Err(Status::unavailable("draining")),
                1 => Err(Status::resource_exhausted("busy")),
                2 => {
                    let mut s = Status::unknown("transport error");
                    s.set_source(Arc::new(std::io::Error::from(
                        std::io::ErrorKind::ConnectionReset,
                    )));
                    Err(s)
                }
                _ => Ok("grasps"),
            };
            async move { reply }
        })
        .await
        .expect("the fourth member answers");
        assert_eq!(value, "grasps");
        assert_eq!(seen, [0, 1, 2, 3]);
        assert_eq!(lock(&p).stats()[3].in_flight, 1, "the lease holds it");
        drop(lease);
        let stats = lock(&p).stats();
        assert_eq!(
            stats.iter().map(|s| s.ejected).collect::<Vec<_>>(),
            [true, false, true, false]
        );
        assert_eq!(
            stats.iter().map(|s| s.failures).collect::<Vec<_>>(),
            [1, 1, 1, 0]
        );
        assert!(stats.iter().all(|s| s.in_flight == 0));
    }

    #[tokio::test]
    async fn an_answer_about_the_request_is_not_retried() {
        for status in [
            Status::invalid_argument("cloud is required"),
            Status::not_found("no gripper named octopus"),
            // Sent by the server (no source): an answer, whatever the code.
            Status::internal("planning thread lost"),
            Status::deadline_exceeded("the deadline had already passed"),
        ] {
            let p = shared(3);
            let mut tries = 0;
            let code = status.code();
            let mut status = Some(status);
            let err = call(&p, soon(5000), 3, |_, _| {
                tries += 1;
                let reply: Result<(), Status> = Err(status.take().expect("one try"));
                async move { reply }
            })
            .await
            .expect_err("the answer is an error");
            assert_eq!((err.code(), tries), (code, 1));
        }
    }

    #[tokio::test]
    async fn retries_stop_at_max_tries_and_return_the_last_status() {
        let p = shared(5);
        let mut tries = 0;
        let err = call(&p, soon(5000), 3, |c, _| {
            tries += 1;
            async move { Err::<(), _>(Status::unavailable(format!("replica {c} down"))) }
        })
        .await
        .expect_err("every try fails");
        assert_eq!(tries, 3);
        assert_eq!(err.message(), "replica 2 down");
    }

    #[tokio::test]
    async fn every_try_gets_only_what_is_left_of_the_deadline() {
        // Each try hangs for 40 ms and then fails; with 100 ms, the third is cut off at the
        // deadline and no fourth starts, though the budget of tries would allow it.
        let p = shared(6);
        let start = Instant::now();
        let deadline = start + Duration::from_millis(100);
        let mut given = Vec::new();
        // When the previous try ended: what is left from then is the most the next may get.
        let ended = std::cell::Cell::new(start);
        let err = call(&p, deadline, 6, |_, remaining| {
            given.push(remaining);
            assert!(
                remaining <= deadline.saturating_duration_since(ended.get()),
                "a try may not outlive the call"
            );
            let ended = &ended;
            async move {
                tokio::time::sleep(Duration::from_millis(40)).await;
                ended.set(Instant::now());
                Err::<(), _>(Status::unavailable("down"))
            }
        })
        .await
        .expect_err("the deadline ends it");
        let elapsed = start.elapsed();
        assert_eq!(err.code(), Code::DeadlineExceeded, "{err}");
        assert_eq!(given.len(), 3, "{given:?}");
        assert!(
            given.windows(2).all(|w| w[1] < w[0]),
            "the budget shrinks: {given:?}"
        );
        assert!(
            elapsed >= Duration::from_millis(100) && elapsed < Duration::from_millis(150),
            "{elapsed:?}"
        );
        assert!(lock(&p).stats().iter().all(|s| s.in_flight == 0));
    }

    #[tokio::test]
    async fn tonic_timeout_is_not_retried_and_an_empty_pool_is_unavailable() {
        let p = shared(3);
        let mut tries = 0;
        let err = call(&p, soon(5000), 3, |_, _| {
            tries += 1;
            let mut s = Status::cancelled("Timeout expired");
            s.set_source(Arc::new(tonic::TimeoutExpired(())));
            async move { Err::<(), _>(s) }
        })
        .await
        .expect_err("timed out");
        assert_eq!((err.code(), tries), (Code::Cancelled, 1));
        assert!(lock(&p).stats().iter().all(|s| !s.ejected));

        let empty = shared(0);
        let err = call(&empty, soon(1000), 3, |_, _| async { Ok::<(), Status>(()) })
            .await
            .expect_err("nothing to call");
        assert_eq!(err.code(), Code::Unavailable);
    }
}
