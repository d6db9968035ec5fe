#!/usr/bin/env python3
"""Checks Kubernetes manifests against the Pod Security Standards' "restricted" profile and this
project's own rules for its pods, and the Secrets deploy/k8s/secrets.sh makes.

    check-pods.py FILE...        (YAML, several documents each; `-` reads stdin)

Restricted (https://kubernetes.io/docs/concepts/security/pod-security-standards/, v1.30 level),
for every pod template (Pod, StatefulSet, Deployment, DaemonSet, ReplicaSet, Job, CronJob) and
every container of it (init and ephemeral ones too): no host namespaces, no privileged or
hostProcess containers, no added capabilities but NET_BIND_SERVICE and `drop: [ALL]`, no
hostPath and only the allowed volume types, no host ports, default /proc mount, only safe
sysctls, allowed SELinux and AppArmor settings, `allowPrivilegeEscalation: false`,
`runAsNonRoot: true` and no `runAsUser: 0`, a RuntimeDefault or Localhost seccomp profile.

The project's own, beyond the profile: a fixed non-root `runAsUser`, `readOnlyRootFilesystem`,
CPU and memory limits, `automountServiceAccountToken: false`, secret volumes readable by group at
most (with `fsGroup` set, so the pod's user reads them through its group). And each Secret
`pointseek-actor-<i>` holds only the CA certificate and the files of its own host
(`pointseek-actor-<i>-0.{pem,key,password}`), and no Secret holds a CA key.

Prints one line per violation (file, object, field, rule) and exits 1 if there is any.
"""
import sys

import yaml

VOLUME_TYPES = {"configMap", "csi", "downwardAPI", "emptyDir", "ephemeral", "persistentVolumeClaim", "projected", "secret"}
SAFE_SYSCTLS = {
    "kernel.shm_rmid_forced", "net.ipv4.ip_local_port_range", "net.ipv4.ip_unprivileged_port_start",
    "net.ipv4.tcp_syncookies", "net.ipv4.ping_group_range", "net.ipv4.ip_local_reserved_ports",
    "net.ipv4.tcp_keepalive_time", "net.ipv4.tcp_fin_timeout", "net.ipv4.tcp_keepalive_intvl",
    "net.ipv4.tcp_keepalive_probes",
}
SELINUX_TYPES = {"", "container_t", "container_init_t", "container_kvm_t", "container_engine_t"}


def pod_spec(obj):
    """The pod spec of a workload object, or None."""
    kind, spec = obj.get("kind"), obj.get("spec") or {}
    if kind == "Pod":
        return spec
    if kind in ("StatefulSet", "Deployment", "DaemonSet", "ReplicaSet", "Job", "ReplicationController"):
        return (spec.get("template") or {}).get("spec")
    if kind == "CronJob":
        return (((spec.get("jobTemplate") or {}).get("spec") or {}).get("template") or {}).get("spec")
    return None


def check_pod(spec, bad):
    psc = spec.get("securityContext") or {}
    for f in ("hostNetwork", "hostPID", "hostIPC"):
        if spec.get(f):
            bad(f"spec.{f}", "host namespaces are not allowed")
    if (psc.get("windowsOptions") or {}).get("hostProcess"):
        bad("securityContext.windowsOptions.hostProcess", "hostProcess is not allowed")
    for s in psc.get("sysctls") or []:
        if s.get("name") not in SAFE_SYSCTLS:
            bad(f"securityContext.sysctls[{s.get('name')}]", "only the safe sysctls are allowed")
    for v in spec.get("volumes") or []:
        types = [k for k in v if k != "name"]
        for t in types:
            if t not in VOLUME_TYPES:
                bad(f"volumes[{v.get('name')}].{t}", "volume type not allowed (hostPath and the like)")
        sec = v.get("secret")
        if sec is not None:
            mode = sec.get("defaultMode", 0o644)
            if mode & 0o037:
                bad(f"volumes[{v.get('name')}].secret.defaultMode", f"{mode:o}: readable by others or writable by group")
            if mode & 0o040 and not psc.get("fsGroup"):
                bad(f"volumes[{v.get('name')}].secret.defaultMode", "group-readable without fsGroup")
    if spec.get("automountServiceAccountToken") is not False:
        bad("spec.automountServiceAccountToken", "must be false (no pod needs the API)")
    if not isinstance(psc.get("runAsUser"), int) or psc.get("runAsUser") == 0:
        bad("securityContext.runAsUser", "a fixed non-root uid is required")
    pod_seccomp = (psc.get("seccompProfile") or {}).get("type")
    containers = []
    for group in ("initContainers", "containers", "ephemeralContainers"):
        containers += [(group, c) for c in spec.get(group) or []]
    if not containers:
        bad("spec.containers", "no container")
    for group, c in containers:
        where = f"{group}[{c.get('name')}]"
        sc = c.get("securityContext") or {}
        if sc.get("privileged"):
            bad(f"{where}.securityContext.privileged", "privileged containers are not allowed")
        if (sc.get("windowsOptions") or {}).get("hostProcess"):
            bad(f"{where}.securityContext.windowsOptions.hostProcess", "hostProcess is not allowed")
        caps = sc.get("capabilities") or {}
        if "ALL" not in (caps.get("drop") or []):
            bad(f"{where}.securityContext.capabilities.drop", "must drop ALL")
        for a in caps.get("add") or []:
            if a != "NET_BIND_SERVICE":
                bad(f"{where}.securityContext.capabilities.add", f"{a} may not be added")
        for p in c.get("ports") or []:
            if p.get("hostPort"):
                bad(f"{where}.ports[{p.get('name')}].hostPort", "host ports are not allowed")
        if sc.get("procMount", "Default") != "Default":
            bad(f"{where}.securityContext.procMount", "must be Default")
        for ctx in (psc, sc):
            se = ctx.get("seLinuxOptions") or {}
            if se.get("type", "") not in SELINUX_TYPES or se.get("user") or se.get("role"):
                bad(f"{where}.seLinuxOptions", "SELinux type/user/role not allowed")
            aa = (ctx.get("appArmorProfile") or {}).get("type", "RuntimeDefault")
            if aa not in ("RuntimeDefault", "Localhost"):
                bad(f"{where}.appArmorProfile", f"{aa} is not allowed")
        if sc.get("allowPrivilegeEscalation") is not False:
            bad(f"{where}.securityContext.allowPrivilegeEscalation", "must be false")
        non_root = sc.get("runAsNonRoot", psc.get("runAsNonRoot"))
        if non_root is not True:
            bad(f"{where}.securityContext.runAsNonRoot", "must be true (pod or container)")
        if sc.get("runAsUser") == 0 or psc.get("runAsUser") == 0:
            bad(f"{where}.securityContext.runAsUser", "must not be 0")
        seccomp = (sc.get("seccompProfile") or {}).get("type", pod_seccomp)
        if seccomp not in ("RuntimeDefault", "Localhost"):
            bad(f"{where}.securityContext.seccompProfile", "RuntimeDefault or Localhost is required")
        if sc.get("readOnlyRootFilesystem") is not True:
            bad(f"{where}.securityContext.readOnlyRootFilesystem", "must be true (write to volumes)")
        limits = (c.get("resources") or {}).get("limits") or {}
        for r in ("cpu", "memory"):
            if r not in limits:
                bad(f"{where}.resources.limits.{r}", "a limit is required")


def check_secret(obj, bad):
    name = (obj.get("metadata") or {}).get("name", "")
    keys = set((obj.get("data") or {}).keys()) | set((obj.get("stringData") or {}).keys())
    for k in keys:
        if k.endswith("ca.key") or k == "ca-key.pem":
            bad(f"data.{k}", "the CA key must stay off the cluster")
    if name.startswith("pointseek-actor-"):
        host = f"{name}-0"
        want = {"ca.pem", f"{host}.pem", f"{host}.key", f"{host}.password"}
        if keys != want:
            bad("data", f"holds {sorted(keys)}: an actor host's Secret holds its own files only ({sorted(want)})")


def main(paths):
    problems = 0
    for path in paths:
        text = sys.stdin.read() if path == "-" else open(path, encoding="utf-8").read()
        for obj in yaml.safe_load_all(text):
            if not isinstance(obj, dict):
                continue
            label = f"{obj.get('kind')}/{(obj.get('metadata') or {}).get('name')}"

            def bad(field, rule, label=label):
                nonlocal problems
                problems += 1
                print(f"{path}: {label}: {field}: {rule}")

            spec = pod_spec(obj)
            if spec is not None:
                check_pod(spec, bad)
            if obj.get("kind") == "Secret":
                check_secret(obj, bad)
    return 1 if problems else 0


if __name__ == "__main__":
    if len(sys.argv) < 2:
        sys.exit(__doc__)
    sys.exit(main(sys.argv[1:]))
