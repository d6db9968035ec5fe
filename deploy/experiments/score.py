"""score.py DEST: score.json of one issue-42 run from DEST/evaluations (see score_run.sh)."""
import json, sys, glob, statistics as st
dest = sys.argv[1]
rows = {}
for f in sorted(glob.glob(f"{dest}/evaluations/*.json")):
    e = json.load(open(f))
    rows.setdefault(e["seed"], []).append(e)
final = max(e["updates"] for es in rows.values() for e in es)
score = {"rule": "mean plain-greedy return over every checkpoint in the last fifth of the run's updates "
                 "(>= 0.8 x final), 100 trials per validation seed",
         "window_from_updates": final * 4 // 5, "final_updates": final, "per_seed": {}}
for seed, es in sorted(rows.items()):
    es.sort(key=lambda e: e["updates"])
    win = [e for e in es if e["updates"] >= final * 4 // 5]
    rl = [e["policies"]["rl"]["mean_return"] for e in win]
    d = {"checkpoints": [e["updates"] for e in win], "rl_mean_returns": rl, "rl": st.mean(rl),
         "rl_sd_over_checkpoints": st.stdev(rl) if len(rl) > 1 else 0.0,
         "revisit_share": st.mean(e["policies"]["rl"]["revisit_share"] for e in win),
         "learned_return": st.mean(e["policies"]["rl"]["learned_mean_return"] for e in win)}
    last5 = es[-5:]
    d["last5_rule"] = {"checkpoints": [e["updates"] for e in last5],
                       "rl": st.mean(e["policies"]["rl"]["mean_return"] for e in last5)}
    for o in ["greedy", "greedy_authors", "greedy_first"]:
        d[o] = es[0]["policies"][o]["mean_return"]
        d[f"rl_minus_{o}"] = d["rl"] - d[o]
        last = es[-1]["paired"][f"rl_vs_{o}"]
        d[f"last_checkpoint_vs_{o}"] = {k: last[k] for k in ["mean_difference", "ci95_low", "ci95_high", "t_test_p", "wilcoxon_p"]}
    score["per_seed"][str(seed)] = d
score["rl_mean_of_seeds"] = st.mean(d["rl"] for d in score["per_seed"].values())
score["last5_rule_rl_mean_of_seeds"] = st.mean(d["last5_rule"]["rl"] for d in score["per_seed"].values())
json.dump(score, open(f"{dest}/score.json", "w"), indent=1)
for s, d in score["per_seed"].items():
    print(f"{s}: rl {d['rl']:.1f} (sd {d['rl_sd_over_checkpoints']:.1f} over {d['checkpoints']}), revisits {d['revisit_share']:.3f}; "
          f"greedy {d['greedy']:.1f} ({d['rl_minus_greedy']:+.1f}), authors {d['greedy_authors']:.1f} ({d['rl_minus_greedy_authors']:+.1f}), "
          f"first {d['greedy_first']:.1f} ({d['rl_minus_greedy_first']:+.1f}); last-5 rule {d['last5_rule']['rl']:.1f}")
print(f"mean of seeds {score['rl_mean_of_seeds']:.1f} (last-5 rule {score['last5_rule_rl_mean_of_seeds']:.1f})")
