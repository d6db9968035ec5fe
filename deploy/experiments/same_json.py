"""same_json.py A B: are two JSON outputs identical once timing and provenance fields are stripped? (issue 46 item 9)"""
import json, sys
DROP = {"steps_per_second", "seconds", "provenance", "git", "version", "wall_s", "uptime_s"}
def strip(v, out):
    if isinstance(v, dict):
        r = {}
        for k, x in v.items():
            if k in DROP or k.endswith("_seconds") or k.endswith("_per_second"): out.add(k); continue
            r[k] = strip(x, out)
        return r
    if isinstance(v, list): return [strip(x, out) for x in v]
    return v
gone = set()
a = strip(json.load(open(sys.argv[1])), gone); b = strip(json.load(open(sys.argv[2])), gone)
print(sys.argv[1], sys.argv[2], "identical" if a == b else "DIFFERENT", "; stripped:", sorted(gone))
