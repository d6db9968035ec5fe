//! The learner-host bridge's unit tests: admission, numbering and credit, expiry, hellos.

use super::*;
use crate::Keys;
use common::cloud::PaddedCloud;

/// Limits of `rate` transitions per second and queues of `depth`, nothing else held back.
fn lim(rate: f64, depth: usize) -> Limits {
    Limits { rate, control_rate: 1e6, depth, max_transition: 1 << 20 }
}

fn transition(actor: u32, seq: u64) -> Vec<u8> {
    let c = PaddedCloud::from_points(&[[1.0, 2.0, 3.0]], 8);
    let h = wire::TransitionHeader::new(actor, 9, seq, seq, seq + 1, 1, 0.5, 0.9, false, 1, None, 8);
    wire::encode_transition(&h, &[(seq, &c), (seq + 1, &c)])
}

fn refused(inbox: &Door, host: &str, reason: &str) -> u64 {
    inbox.settle();
    inbox.lock().unwrap().hosts[host].stats.refused.get(reason).copied().unwrap_or(0)
}

#[test]
fn bad_messages_are_refused_and_counted_per_host() {
    let inbox = Door::new(HostBook::default(), lim(1e6, 16));
    let good = envelope::encode(Kind::Transition, 5, 0, &transition(0, 0));
    admit(&inbox, "a", &good);
    let mut crc = envelope::encode(Kind::Transition, 5, 1, &transition(0, 1));
    let n = crc.len();
    crc[n - 1] ^= 1;
    admit(&inbox, "a", &crc);
    admit(&inbox, "a", &crc[..20]);
    let mut version = transition(0, 2);
    version[4] = 99; // the inner message speaks another wire version
    admit(&inbox, "a", &envelope::encode(Kind::Transition, 5, 2, &version));
    admit(&inbox, "a", &envelope::encode(Kind::Transition, 5, 3, b"not a transition"));
    admit(&inbox, "a", &envelope::encode(Kind::Transition, 5, 0, &transition(0, 0))); // replayed
    admit(&inbox, "b", &envelope::encode(Kind::Transition, 6, 0, &transition(0, 0)));
    let g = inbox.lock().unwrap();
    assert_eq!(g.hosts["a"].queue.len(), 1);
    assert_eq!(g.hosts["a"].stats.received, 4, "the two undecodable envelopes are not received");
    assert_eq!(g.hosts["b"].queue.len(), 1, "another host is not affected");
    let undecodable = &g.hosts["a"].stats.undecodable;
    assert_eq!((undecodable.get("crc"), undecodable.get("malformed")), (Some(&1), Some(&1)));
    assert_eq!(g.undecodable, 2);
    drop(g);
    assert_eq!(refused(&inbox, "a", "crc"), 0);
    assert_eq!(refused(&inbox, "a", "malformed"), 1);
    assert_eq!(refused(&inbox, "a", "wire_version"), 1);
    assert_eq!(refused(&inbox, "a", "out_of_order"), 1);
    // The CRC-damaged message's number was never seen: it counts as lost when seq 2 arrives.
    assert_eq!(inbox.lock().unwrap().hosts["a"].stats.lost, 1);
}

/// Junk under a host's key (anyone on the network can send it; its signature cannot be
/// checked) changes nothing of that host: not its counters, not its last-seen time, not its
/// expiry; nor does it create a host. Counted apart. (Before issue 45 it bumped `received`,
/// `refused` and the expiry clock, so a silent host under a stream of junk never expired.)
#[test]
fn junk_under_a_hosts_key_changes_nothing_of_that_host() {
    for users in [None, Some(BTreeMap::from([("a".to_string(), b"pw-a".to_vec())]))] {
        let authenticated = users.is_some();
        let inbox = Door::new(users.map_or_else(HostBook::default, HostBook::with_users), lim(1e6, 16));
        let msg =
            |seq: u64| envelope::encode_signed(Kind::Transition, 5, seq, &transition(0, seq), Some(("a", b"pw-a")));
        admit(&inbox, "a", &msg(0));
        let t0 = Instant::now();
        let before = {
            let mut g = inbox.lock().unwrap();
            let r = g.hosts.get_mut("a").unwrap();
            r.touched = Some(t0);
            (r.stats.clone(), r.incarnation, r.next_seq, r.done)
        };
        let mut junk = msg(1);
        let n = junk.len();
        junk[n - 1] ^= 1;
        for _ in 0..100 {
            admit(&inbox, "a", &junk);
            admit(&inbox, "a", &junk[..20]);
            admit(&inbox, "a", b"not even an envelope");
            admit(&inbox, "z", &junk);
        }
        let mut g = inbox.lock().unwrap();
        let r = &g.hosts["a"];
        let mut stats = r.stats.clone();
        assert_eq!(stats.undecodable.values().sum::<u64>(), 300, "authenticated {authenticated}");
        stats.undecodable.clear();
        assert_eq!((stats, r.incarnation, r.next_seq, r.done), before, "authenticated {authenticated}");
        assert_eq!(r.touched, Some(t0));
        assert!(!g.hosts.contains_key("z"), "junk made up a host");
        assert_eq!(g.undecodable, if authenticated { 300 } else { 400 }, "z is unknown to the dictionary");
        // Silent apart from the junk (and its one transition forwarded), it expires on time.
        g.hosts.get_mut("a").unwrap().queue.clear();
        let mut ids = IdMap { ids: HashMap::new(), next_id: REMOTE_ID_BASE, per_host: HashMap::new(), cap: 2 };
        assert_eq!(expire_hosts(&mut g, &mut ids, Duration::from_secs(10), t0 + Duration::from_secs(10)), ["a"]);
    }
}

fn transition_returning(seq: u64, ret: f32, discount: f32) -> Vec<u8> {
    let c = PaddedCloud::from_points(&[[1.0, 2.0, 3.0]], 8);
    let h = wire::TransitionHeader::new(0, 9, seq, seq, seq + 1, 1, ret, discount, false, 1, None, 8);
    wire::encode_transition(&h, &[(seq, &c), (seq + 1, &c)])
}

/// Returns beyond what eq. (1) can pay in n steps under the learner host's config, and
/// discounts outside [0, 1], are refused and counted per host; the largest legitimate return
/// gets in. (On main any finite return was trained on.)
#[test]
fn returns_beyond_what_eq1_can_pay_are_refused() {
    let cfg = Config::preset(common::config::Preset::Cpu);
    let bound = max_abs_return(&cfg);
    // cpu: 1.25 per point, 64 × 48 rays, 3 steps of γ 0.9.
    let rays = (cfg.sensor.width * cfg.sensor.height) as f64;
    assert!(bound >= 1.25 * rays && bound.is_finite(), "{bound}");
    let inbox = Door::new(HostBook::default().bounding(&cfg), lim(1e6, 16));
    let send = |seq: u64, ret: f32, discount: f32| {
        admit(&inbox, "a", &envelope::encode(Kind::Transition, 5, seq, &transition_returning(seq, ret, discount)))
    };
    send(0, 1e9, 0.9);
    send(1, f32::NAN, 0.9);
    send(2, -(bound as f32) * 1.01, 0.9);
    send(3, (bound as f32) * 0.999, 0.729);
    send(4, 12.5, 0.0);
    send(5, 12.5, 1.5);
    assert_eq!(refused(&inbox, "a", "return_bound"), 3);
    assert_eq!(refused(&inbox, "a", "malformed"), 1);
    assert_eq!(inbox.lock().unwrap().hosts["a"].queue.len(), 2);
}

#[test]
fn a_flood_is_cut_to_the_rate_and_the_queue_is_bounded() {
    let inbox = Door::new(HostBook::default(), lim(100.0, 1000));
    for seq in 0..500 {
        admit(&inbox, "flood", &envelope::encode(Kind::Transition, 1, seq, &transition(0, seq)));
    }
    // One second's burst (100) is admitted at once, the rest refused as a flood.
    let queued = inbox.lock().unwrap().hosts["flood"].queue.len() as u64;
    assert!((100..=110).contains(&queued), "{queued}");
    assert_eq!(refused(&inbox, "flood", "flood"), 500 - queued);
    let inbox = Door::new(HostBook::default(), lim(1e6, 16));
    for seq in 0..50 {
        admit(&inbox, "slow", &envelope::encode(Kind::Transition, 1, seq, &transition(0, seq)));
    }
    assert_eq!(inbox.lock().unwrap().hosts["slow"].queue.len(), 16);
    assert_eq!(refused(&inbox, "slow", "overflow"), 34);
    // Refused transitions are done (credit) as soon as they are refused; queued ones when forwarded.
    assert_eq!(inbox.lock().unwrap().hosts["slow"].done, 34);
}

#[test]
fn a_host_signing_as_another_is_refused_and_changes_nothing_of_that_host() {
    let users: BTreeMap<String, Vec<u8>> =
        [("a".to_string(), b"pw-a".to_vec()), ("b".to_string(), b"pw-b".to_vec())].into();
    let inbox = Door::new(HostBook::with_users(users), lim(1e6, 16));
    let signed = |host: &str, key: &[u8], inc: u64, seq: u64| {
        envelope::encode_signed(Kind::Transition, inc, seq, &transition(0, seq), Some((host, key)))
    };
    for seq in 0..3 {
        admit(&inbox, "a", &signed("a", b"pw-a", 5, seq));
    }
    let before = {
        let g = inbox.lock().unwrap();
        (g.hosts["a"].incarnation, g.hosts["a"].next_seq, g.hosts["a"].done, g.hosts["a"].stats.last_seen_unix_ms)
    };
    // b (authenticated as b) publishes under a's key: signed with its own password, with a's
    // name, and unsigned; a new incarnation would reset a's numbering and credit.
    admit(&inbox, "a", &signed("b", b"pw-b", 99, 0));
    admit(&inbox, "a", &signed("a", b"pw-b", 99, 0));
    admit(&inbox, "a", &envelope::encode(Kind::Transition, 99, 0, &transition(0, 0)));
    // And under a host the dictionary does not know.
    admit(&inbox, "c", &signed("c", b"pw-b", 1, 0));
    let g = inbox.lock().unwrap();
    let a = &g.hosts["a"];
    assert_eq!((a.incarnation, a.next_seq, a.done, a.stats.last_seen_unix_ms), before);
    assert_eq!(a.queue.len(), 3);
    assert_eq!(a.stats.refused.get("identity"), Some(&3));
    assert_eq!(g.identity_refused, 3);
    assert_eq!(inbox.gate.unknown(), 1, "c is no host of the dictionary");
    assert!(!g.hosts.contains_key("c"));
    drop(g);
    admit(&inbox, "b", &signed("b", b"pw-b", 7, 0));
    assert_eq!(inbox.lock().unwrap().hosts["b"].queue.len(), 1, "b under its own name gets in");
}

/// Issue 45 item 2: a validly signed message of an older incarnation reset the host's
/// numbering, credit and hello before any freshness check, so an old captured message
/// followed by the host's own next one made its transitions count twice. Incarnations now
/// only grow, an older one is refused before it touches anything, and status and hello
/// messages are numbered like transitions: the replay admits nothing twice.
#[test]
fn a_replayed_message_of_an_older_incarnation_admits_nothing_twice() {
    let users = BTreeMap::from([("a".to_string(), b"pw-a".to_vec())]);
    let inbox = Door::new(HostBook::with_users(users), lim(1e6, 64));
    let signed = |kind: Kind, inc: u64, seq: u64, payload: &[u8]| {
        envelope::encode_signed(kind, inc, seq, payload, Some(("a", b"pw-a")))
    };
    let status = |inc: u64, seq: u64| {
        let s = HostStatus { dropped: seq, buffered: 0, sent: 0, weights_version: 0 };
        signed(Kind::Status, inc, seq, bytemuck::bytes_of(&s))
    };
    // The first process (incarnation 10): five transitions and a status, all captured.
    let captured: Vec<Vec<u8>> =
        (0..5).map(|q| signed(Kind::Transition, 10, q, &transition(0, q))).chain([status(10, 0)]).collect();
    for m in &captured {
        admit(&inbox, "a", m);
    }
    // It restarts as 11 and sends three.
    for q in 0..3 {
        admit(&inbox, "a", &signed(Kind::Transition, 11, q, &transition(0, q)));
    }
    admit(&inbox, "a", &status(11, 0));
    // The captured messages of 10, replayed: refused, and nothing of 11's state moves.
    let before = {
        let g = inbox.lock().unwrap();
        let a = &g.hosts["a"];
        (a.incarnation, a.next_seq, a.done, a.next_status_seq)
    };
    for m in &captured {
        admit(&inbox, "a", m);
    }
    {
        let g = inbox.lock().unwrap();
        let a = &g.hosts["a"];
        assert_eq!((a.incarnation, a.next_seq, a.done, a.next_status_seq), before);
    }
    assert_eq!(refused(&inbox, "a", "stale_incarnation"), 6);
    // 11 goes on: its next transition is taken; its own status replayed is not.
    admit(&inbox, "a", &signed(Kind::Transition, 11, 3, &transition(0, 3)));
    admit(&inbox, "a", &status(11, 1));
    admit(&inbox, "a", &status(11, 0));
    assert_eq!(refused(&inbox, "a", "out_of_order"), 1);
    let g = inbox.lock().unwrap();
    let a = &g.hosts["a"];
    assert_eq!(a.queue.len(), 5 + 3 + 1, "a transition was admitted twice");
    assert_eq!(a.stats.dropped_at_host, 1, "an old status overwrote a newer one");
    assert_eq!((a.incarnation, a.next_seq), (11, 4));
}

/// Issue 45 item 1: each new incarnation resets a host's numbering and has its config checked
/// and full weights sent again, and nothing limited how often; status and hello messages had
/// no rate at all. Now a host's incarnations are taken [`INCARNATION_BURST`] at once and then
/// one per 1 / [`INCARNATION_RATE`] seconds, and its control messages at the gate's rate.
#[test]
fn a_host_restarting_in_a_loop_or_chattering_is_held_to_a_rate() {
    let inbox = Door::new(HostBook::default(), Limits { control_rate: 50.0, ..lim(1e6, 16) });
    let status =
        |inc: u64, seq: u64| envelope::encode(Kind::Status, inc, seq, bytemuck::bytes_of(&HostStatus::default()));
    for inc in 1..=20 {
        admit(&inbox, "a", &status(inc, 0));
    }
    assert_eq!(refused(&inbox, "a", "incarnation_rate"), 20 - INCARNATION_BURST as u64);
    assert_eq!(inbox.lock().unwrap().hosts["a"].incarnation, INCARNATION_BURST as u64);
    for seq in 1..=200 {
        admit(&inbox, "b", &status(1, seq));
    }
    let taken = inbox.lock().unwrap().hosts["b"].stats.received;
    assert!((50..=52).contains(&taken), "{taken} of 200 statuses at once were read");
    assert_eq!(refused(&inbox, "b", "control_flood"), 200 - taken);
}

#[test]
fn incarnations_grow_across_restarts_and_a_bad_record_is_refused_by_name() {
    let dir = tempfile::tempdir().unwrap();
    let f = dir.path().join("bridge").join("incarnation");
    let a = crate::next_incarnation(&f).unwrap();
    let b = crate::next_incarnation(&f).unwrap();
    assert!(b > a && a > 0);
    assert_eq!(std::fs::read_to_string(&f).unwrap().trim(), b.to_string());
    // A record from the future (a clock set back since): still one more.
    std::fs::write(&f, format!("{}\n", crate::now_us() + 3_600_000_000)).unwrap();
    let c = crate::next_incarnation(&f).unwrap();
    assert!(c > crate::now_us() + 3_000_000_000);
    std::fs::write(&f, "not a number\n").unwrap();
    let e = crate::next_incarnation(&f).unwrap_err().to_string();
    assert!(e.contains(&f.display().to_string()), "{e}");
}

#[test]
fn a_crafted_last_sequence_number_is_refused_without_overflow() {
    let inbox = Door::new(HostBook::default(), lim(1e6, 16));
    admit(&inbox, "a", &envelope::encode(Kind::Transition, 5, u64::MAX - 1, &transition(0, 0)));
    admit(&inbox, "a", &envelope::encode(Kind::Transition, 5, u64::MAX, &transition(0, 0)));
    assert_eq!(refused(&inbox, "a", "malformed"), 1);
}

#[test]
fn made_up_host_names_cannot_grow_memory() {
    let inbox = Door::new(HostBook::default(), lim(1e6, 4));
    let m = envelope::encode(Kind::Transition, 1, 0, &transition(0, 0));
    for i in 0..MAX_HOSTS + 10 {
        admit(&inbox, &format!("h{i}"), &m);
    }
    let g = inbox.lock().unwrap();
    assert_eq!(g.hosts.len(), MAX_HOSTS);
    assert_eq!(inbox.gate.unknown(), 10);
}

/// Hands everything queued on to the (imagined) replay server, as `forward_transitions` does.
fn forward_all(inbox: &Door) {
    for r in inbox.lock().unwrap().hosts.values_mut() {
        let n = r.queue.len() as u64;
        r.queue.clear();
        (r.done, r.stats.forwarded) = (r.done + n, r.stats.forwarded + n);
    }
}

#[test]
fn a_restarted_bridge_continues_each_hosts_numbering_and_credit() {
    let dir = tempfile::tempdir().unwrap();
    let file = dir.path().join("hosts.json");
    let inbox = Door::new(HostBook::default(), lim(1e6, 16));
    for seq in 0..5 {
        admit(&inbox, "a", &envelope::encode(Kind::Transition, 5, seq, &transition(0, seq)));
    }
    forward_all(&inbox);
    std::fs::write(&file, serde_json::to_vec(&inbox.hosts_file()).unwrap()).unwrap();
    // The bridge restarts: the same host goes on with its next number.
    let restarted = Door::new(HostBook::default(), lim(1e6, 16));
    let _ids = IdMap::restore(&file, &restarted, 16);
    admit(&restarted, "a", &envelope::encode(Kind::Transition, 5, 5, &transition(0, 5)));
    let g = restarted.lock().unwrap();
    let a = &g.hosts["a"];
    assert_eq!(a.stats.lost, 0, "what the host sent before the restart counted as lost");
    assert_eq!((a.done, a.queue.len(), a.stats.forwarded), (5, 1, 5), "the credit did not continue");
    drop(g);
    // A crash loses at most what came after the last write: counted as lost, and credited.
    admit(&restarted, "a", &envelope::encode(Kind::Transition, 5, 8, &transition(0, 8)));
    assert_eq!(restarted.lock().unwrap().hosts["a"].stats.lost, 2);
    assert_eq!(restarted.lock().unwrap().hosts["a"].done, 7);
    // Written with three transitions still queued, then killed: those are credited to
    // the host (a successor never forwards them) and counted lost, so its window stays whole.
    admit(&restarted, "a", &envelope::encode(Kind::Transition, 5, 9, &transition(0, 9)));
    assert_eq!(restarted.lock().unwrap().hosts["a"].queue.len(), 3); // 5, 8 and 9
    std::fs::write(&file, serde_json::to_vec(&restarted.hosts_file()).unwrap()).unwrap();
    let again = Door::new(HostBook::default(), lim(1e6, 16));
    let _ids = IdMap::restore(&file, &again, 16);
    admit(&again, "a", &envelope::encode(Kind::Transition, 5, 10, &transition(0, 10)));
    let g = again.lock().unwrap();
    let a = &g.hosts["a"];
    assert_eq!((a.done, a.next_seq, a.queue.len()), (10, 11, 1), "the queued ones were not credited");
    assert_eq!(a.stats.lost, 5);
}

#[test]
fn hosts_silent_past_the_expiry_are_forgotten_with_their_ids() {
    let inbox = Door::new(HostBook::default(), lim(1e6, 16));
    let mut ids = IdMap::restore(std::path::Path::new("/nonexistent/hosts.json"), &inbox, 2);
    let t0 = Instant::now();
    for h in ["a", "b", "c"] {
        admit(&inbox, h, &envelope::encode(Kind::Transition, 1, 0, &transition(0, 0)));
    }
    forward_all(&inbox);
    // c still has a transition queued: it is not forgotten while it does.
    admit(&inbox, "c", &envelope::encode(Kind::Transition, 1, 1, &transition(0, 1)));
    let (a0, _) = ids.global("a", 0).unwrap();
    assert!(ids.global("a", 1).is_some());
    assert_eq!(ids.global("a", 2), None, "more actors than transport.max_actors_per_host");
    // Ten seconds later, with a 5-second expiry; b was heard from at 8 s.
    let now = t0 + Duration::from_secs(10);
    inbox.lock().unwrap().hosts.get_mut("b").unwrap().touched = Some(t0 + Duration::from_secs(8));
    let gone = expire_hosts(&mut inbox.lock().unwrap(), &mut ids, Duration::from_secs(5), now);
    assert_eq!(gone, ["a"]);
    let g = inbox.lock().unwrap();
    assert_eq!(g.hosts.keys().collect::<Vec<_>>(), ["b", "c"]);
    assert_eq!(hosts_file(&g, 0).expired_hosts, 1);
    drop(g);
    // a comes back: a new host, with new ids (its old streams expire in the server).
    let (again, new) = ids.global("a", 0).unwrap();
    assert!(new && again != a0);
    assert!(ids.global("a", 1).is_some(), "the expired host's actors still counted against its cap");
}

#[test]
fn a_host_whose_hello_differs_is_refused_naming_the_field_and_its_transitions_are_credited() {
    let ours = common::config::Config::default();
    let mut theirs = ours.clone();
    theirs.rainbow.gamma = 0.5;
    let mut fine = ours.clone();
    fine.rainbow.lr = 1.0; // the learner's business only
    let inbox = Door::new(HostBook::default().checking(Hello::of(&ours)), lim(1e6, 16));
    let hello = |cfg: &common::config::Config| envelope::encode(Kind::Hello, 3, 0, &Hello::of(cfg).encode());
    admit(&inbox, "odd", &hello(&theirs));
    admit(&inbox, "ok", &hello(&fine));
    for seq in 0..3 {
        for h in ["odd", "ok"] {
            admit(&inbox, h, &envelope::encode(Kind::Transition, 3, seq, &transition(0, seq)));
        }
    }
    let g = inbox.lock().unwrap();
    let why = g.hosts["odd"].hello.clone().unwrap().unwrap_err();
    let expected = format!("rainbow.gamma is 0.5 on odd and {} on the learner host", ours.rainbow.gamma);
    assert!(why.contains(&expected), "{why}");
    assert_eq!(g.hosts["odd"].queue.len(), 0);
    assert_eq!(g.hosts["odd"].done, 3, "refused transitions are credited");
    assert_eq!(g.hosts["odd"].stats.lost, 0);
    assert_eq!(g.hosts["ok"].hello, Some(Ok(())));
    assert_eq!(g.hosts["ok"].queue.len(), 3);
    drop(g);
    assert_eq!(refused(&inbox, "odd", "incompatible"), 3);
    // A hello that is not one.
    admit(&inbox, "ok", &envelope::encode(Kind::Hello, 3, 1, b"{not json"));
    assert_eq!(refused(&inbox, "ok", "malformed"), 1);
    // A new incarnation of a refused host is checked again: its first message (a status)
    // does not inherit the old verdict, and its own hello decides.
    let status = HostStatus::default();
    admit(&inbox, "odd", &envelope::encode(Kind::Status, 4, 0, bytemuck::bytes_of(&status)));
    assert_eq!(inbox.lock().unwrap().hosts["odd"].hello, None);
    let h = envelope::encode(Kind::Hello, 4, 1, &Hello::of(&fine).encode());
    admit(&inbox, "odd", &h);
    assert_eq!(inbox.lock().unwrap().hosts["odd"].hello, Some(Ok(())));
}

/// Issue 45 item 8: transitions were accepted before the host's hello had been checked. Now
/// a learner host that checks configs refuses them (`no_hello`, credited so the window moves)
/// until the hello of that incarnation passes; the verdict is kept in the hosts file, so a
/// restarted learner-host bridge goes on admitting a checked host at once, and a new
/// incarnation is refused again until its own hello.
#[test]
fn transitions_before_the_hosts_hello_are_refused_and_a_checked_host_survives_a_restart() {
    let cfg = common::config::Config::default();
    let dir = tempfile::tempdir().unwrap();
    let file = dir.path().join("hosts.json");
    let inbox = Door::new(HostBook::default().checking(Hello::of(&cfg)), lim(1e6, 16));
    let t = |inc: u64, seq: u64| envelope::encode(Kind::Transition, inc, seq, &transition(0, seq));
    for seq in 0..3 {
        admit(&inbox, "a", &t(5, seq));
    }
    assert_eq!(refused(&inbox, "a", "no_hello"), 3);
    {
        let g = inbox.lock().unwrap();
        assert_eq!((g.hosts["a"].queue.len(), g.hosts["a"].done), (0, 3), "refused, and credited");
    }
    admit(&inbox, "a", &envelope::encode(Kind::Hello, 5, 0, &Hello::of(&cfg).encode()));
    admit(&inbox, "a", &t(5, 3));
    assert_eq!(inbox.lock().unwrap().hosts["a"].queue.len(), 1);
    forward_all(&inbox);
    std::fs::write(&file, serde_json::to_vec(&inbox.hosts_file()).unwrap()).unwrap();
    // Restarted: the same incarnation goes on without a new hello.
    let restarted = Door::new(HostBook::default().checking(Hello::of(&cfg)), lim(1e6, 16));
    let _ids = IdMap::restore(&file, &restarted, 16);
    admit(&restarted, "a", &t(5, 4));
    assert_eq!(restarted.lock().unwrap().hosts["a"].queue.len(), 1, "a checked host was refused after a restart");
    // A new incarnation: refused until its own hello.
    admit(&restarted, "a", &t(6, 0));
    assert_eq!(refused(&restarted, "a", "no_hello"), 4);
}

/// Issue 45 item 1 (its log part): the refusal of a hello quoted the peer's value and name
/// as sent, so a hello could write newlines and escape sequences, or megabytes, into the
/// learner host's log and the refusal it sends back. Both are now escaped and cut.
#[test]
fn a_hellos_refusal_shows_the_peers_strings_escaped_and_cut() {
    let ours = common::config::Config::default();
    let inbox = Door::new(HostBook::default().checking(Hello::of(&ours)), lim(1e6, 16));
    let mut theirs = Hello::of(&ours);
    let evil = format!("0.5\n2026-12-24T00:00:00Z ERROR forged line \u{1b}[31m{}\u{202e}", "x".repeat(40_000));
    for (k, v) in theirs.compatibility.iter_mut() {
        if k == "rainbow.gamma" {
            *v = evil.clone();
        }
    }
    admit(&inbox, "odd", &envelope::encode(Kind::Hello, 3, 0, &theirs.encode()));
    let why = inbox.lock().unwrap().hosts["odd"].hello.clone().unwrap().unwrap_err();
    assert!(why.contains("rainbow.gamma is 0.5\\u{a}2026"), "{why:.300}");
    assert!(!why.contains('\n') && !why.contains('\u{1b}') && !why.contains('\u{202e}'), "{why:.300}");
    assert!(why.len() < 1_000, "the refusal is {} bytes", why.len());
    assert!(why.contains("more characters"), "{why:.300}");
    // A hello larger than any config's is not read at all: the gate refuses it by size.
    let huge = format!("{evil}{}", "x".repeat(crate::gate::MAX_HELLO));
    for (k, v) in theirs.compatibility.iter_mut() {
        if k == "rainbow.gamma" {
            v.clone_from(&huge);
        }
    }
    admit(&inbox, "big", &envelope::encode(Kind::Hello, 3, 0, &theirs.encode()));
    assert_eq!(refused(&inbox, "big", "oversized"), 1);
    assert_eq!(inbox.lock().unwrap().hosts["big"].hello, None);
}

#[test]
fn keys_name_their_host() {
    let k = Keys::new(&common::config::TransportConfig::default());
    assert_eq!(k.host_of(&k.up("node-3")), Some("node-3"));
    assert_eq!(k.host_of("pointseek/up/a/b"), None);
    assert_eq!(k.host_of("pointseek/up/"), None);
    assert_eq!(k.host_of("other/up/a"), None);
}
