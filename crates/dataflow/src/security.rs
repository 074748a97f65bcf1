//! The bus's security keys (`[bus.tls]`, `[bus.auth]`, `[[bus.access]]`)
//! and their mapping onto zenoh's own configuration: TLS with optional
//! mutual authentication, user/password authentication, and an
//! access-control policy scoped to one run's keys. All of it is off by
//! default (plain TCP, or an in-process bus). One `[bus]` describes a whole
//! secured bus: each participant adds who it is (`bus.auth.user`), a
//! session that listens enforces the policy, and [`router_config`] writes
//! the same policy, certificates and users for a zenohd router
//! (`newton router-config`); a client ignores what only a listener uses.

use crate::config::InvalidKey;
use crate::DataflowError;
use newton_msgs::topics;
use serde::Deserialize;
use serde_json::{json, Value};
use std::path::{Path, PathBuf};

/// `[bus.tls]`: the certificates of `tls/HOST:PORT` endpoints.
#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct TlsConfig {
    /// The certificate authority that signed the other side's certificate.
    pub root_ca: PathBuf,
    /// This participant's certificate (PEM): needed to listen, and to
    /// connect when `mutual` is on.
    pub certificate: Option<PathBuf>,
    /// The private key of `certificate` (PEM).
    pub private_key: Option<PathBuf>,
    /// Mutual TLS: a listener refuses a participant without a certificate
    /// its CA signed, and access rules can name certificate common names.
    #[serde(default)]
    pub mutual: bool,
}

/// `[bus.auth]`: user/password authentication.
#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct AuthConfig {
    /// The user this participant connects as.
    pub user: Option<String>,
    /// A file whose first line is `user`'s password (kept out of
    /// pipeline.toml, which every recording carries).
    pub password_file: Option<PathBuf>,
    /// A listener's known users: a file of `user:password` lines.
    pub users_file: Option<PathBuf>,
}

/// One `[[bus.access]]` rule: what the named users (or certificate common
/// names) may do with this run's keys. Everything not allowed is denied,
/// to everyone, once a rule exists.
#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct AccessRule {
    #[serde(default)]
    pub users: Vec<String>,
    #[serde(default)]
    pub cert_common_names: Vec<String>,
    /// Receive the run's messages and see who is present (a viewer).
    #[serde(default)]
    pub subscribe: bool,
    /// Publish the run's messages, announce presence, serve queries (a stage).
    #[serde(default)]
    pub publish: bool,
    /// With `publish`: only as these participants (`tracker`, `trainer.2`):
    /// their topics `newton/<run>/<participant>/**`, presence, heartbeat
    /// and query API. A stage that authenticates as itself then cannot
    /// publish another stage's messages. Empty: as anyone in the run.
    #[serde(default)]
    pub participants: Vec<String>,
    /// Ask the participants' query API (`newton-query/<run>/*`).
    #[serde(default)]
    pub query: bool,
}

/// The security part of `[bus]`, checked once when the pipeline is read.
pub(crate) fn validate(
    tls: Option<&TlsConfig>,
    auth: Option<&AuthConfig>,
    access: &[AccessRule],
) -> Result<(), InvalidKey> {
    if let Some(t) = tls {
        if t.certificate.is_some() != t.private_key.is_some() {
            return Err(InvalidKey::new(
                "bus.tls.certificate",
                "give both `certificate` and `private_key`, or neither",
            ));
        }
        if t.mutual && t.certificate.is_none() {
            return Err(InvalidKey::new(
                "bus.tls.mutual",
                "mutual TLS needs this participant's `certificate` and `private_key`",
            ));
        }
    }
    if let Some(a) = auth {
        if a.user.is_some() != a.password_file.is_some() {
            return Err(InvalidKey::new("bus.auth.user", "give both `user` and `password_file`, or neither"));
        }
        if let Some(u) = &a.user {
            if u.is_empty() || u.contains(':') {
                return Err(InvalidKey::new("bus.auth.user", "a user name is non-empty and has no ':'"));
            }
        }
    }
    for (i, r) in access.iter().enumerate() {
        if r.users.is_empty() && r.cert_common_names.is_empty() {
            return Err(InvalidKey::new(
                "bus.access",
                format!("rule {} names no `users` and no `cert_common_names`", i + 1),
            ));
        }
        if !r.participants.is_empty() && !r.publish {
            return Err(InvalidKey::new(
                "bus.access",
                format!("rule {}: `participants` limits `publish`, which it does not allow", i + 1),
            ));
        }
        let name_ok = |p: &str| {
            !p.is_empty()
                && p.chars().all(|c| c.is_ascii_alphanumeric() || c == '_' || c == '-' || c == '.')
                && topics::split_instance(p).is_some()
        };
        if let Some(bad) = r.participants.iter().find(|p| !name_ok(p)) {
            return Err(InvalidKey::new(
                "bus.access",
                format!(
                    "rule {}: `{bad}` is not a participant name (a stage, `trainer.2`, `recorder` or `external`)",
                    i + 1
                ),
            ));
        }
        if !(r.subscribe || r.publish || r.query) {
            return Err(InvalidKey::new(
                "bus.access",
                format!("rule {} allows nothing: set subscribe, publish or query", i + 1),
            ));
        }
    }
    Ok(())
}

fn path_str(key: &str, p: &Path) -> Result<String, DataflowError> {
    if !p.is_file() {
        return Err(DataflowError::Config(format!("`{key}`: no file {}", p.display())));
    }
    Ok(p.display().to_string())
}

/// zenoh configuration entries (key path, value) for the TLS and
/// authentication keys; `listens` says whether this side serves endpoints.
pub(crate) fn zenoh_entries(
    tls: Option<&TlsConfig>,
    auth: Option<&AuthConfig>,
    listens: bool,
) -> Result<Vec<(String, Value)>, DataflowError> {
    let mut out = Vec::new();
    let mut put = |k: &str, v: Value| out.push((k.to_string(), v));
    if let Some(t) = tls {
        put("transport/link/tls/root_ca_certificate", json!(path_str("bus.tls.root_ca", &t.root_ca)?));
        put("transport/link/tls/enable_mtls", json!(t.mutual));
        if let (Some(c), Some(k)) = (&t.certificate, &t.private_key) {
            let (c, k) = (path_str("bus.tls.certificate", c)?, path_str("bus.tls.private_key", k)?);
            if listens {
                put("transport/link/tls/listen_certificate", json!(c));
                put("transport/link/tls/listen_private_key", json!(k));
            }
            if t.mutual {
                put("transport/link/tls/connect_certificate", json!(c));
                put("transport/link/tls/connect_private_key", json!(k));
            }
        } else if listens {
            return Err(DataflowError::Config(
                "`bus.tls`: listening on TLS needs this participant's `certificate` and `private_key`".into(),
            ));
        }
    }
    if let Some(a) = auth {
        if let (Some(user), Some(pf)) = (&a.user, &a.password_file) {
            let text = std::fs::read_to_string(pf)
                .map_err(|e| DataflowError::Config(format!("`bus.auth.password_file`: {}: {e}", pf.display())))?;
            let password = text.lines().next().unwrap_or_default().trim().to_string();
            if password.is_empty() {
                return Err(DataflowError::Config(format!(
                    "`bus.auth.password_file`: {} has no password on its first line",
                    pf.display()
                )));
            }
            put("transport/auth/usrpwd/user", json!(user));
            put("transport/auth/usrpwd/password", json!(password));
        }
        if let Some(f) = &a.users_file {
            if listens {
                put("transport/auth/usrpwd/dictionary_file", json!(path_str("bus.auth.users_file", f)?));
            }
        }
    }
    Ok(out)
}

/// A zenohd configuration serving `listen` with `cfg`'s TLS listener,
/// known users and access rules for run `run`, and the bus's patience with
/// slow consumers (JSON, which JSON5 reads).
pub fn router_config(cfg: &crate::BusConfig, run: &str, listen: &[String]) -> Result<Value, DataflowError> {
    let mut root = json!({
        "mode": "router",
        "listen": { "endpoints": listen },
        "scouting": { "multicast": { "enabled": false } },
    });
    // The router is nobody: it connects as no user, so it needs no password.
    let users_only = cfg.auth.as_ref().map(|a| AuthConfig { user: None, password_file: None, ..a.clone() });
    let mut entries = zenoh_entries(cfg.tls.as_ref(), users_only.as_ref(), true)?;
    entries.push((crate::bus::BLOCK_WAIT_KEY.to_string(), json!(crate::bus::block_wait_us(cfg))));
    entries.push((crate::bus::LEASE_KEY.to_string(), json!(crate::bus::lease_ms(cfg))));
    for (path, value) in entries {
        let mut table = &mut root;
        for part in path.split('/') {
            table = table
                .as_object_mut()
                .map(|o| o.entry(part.to_string()).or_insert_with(|| json!({})))
                .ok_or_else(|| DataflowError::Config(format!("{path}: not a table")))?;
        }
        *table = value;
    }
    if !cfg.access.is_empty() {
        root["access_control"] = access_control(run, &cfg.access);
    }
    Ok(root)
}

/// zenoh's `access_control` section for `rules` on run `run`: default
/// deny, and for each rule the messages its permissions need, both ways
/// through the enforcing node, on the run's keys only.
pub fn access_control(run: &str, rules: &[AccessRule]) -> Value {
    let data = vec![topics::run_wildcard(run)];
    let presence = vec![format!("newton-presence/{run}/*"), format!("newton-heartbeat/{run}/*")];
    let query = vec![format!("newton-query/{run}/*")];
    // The resend caches (`bus.resend_depth`) of every topic: heartbeats
    // published and cache queries served under `<topic>/@adv/...`, which
    // the run's `**` does not match (zenoh's wildcards skip `@` chunks).
    let resend = |data: &[String]| data.iter().map(|k| format!("{k}/@adv/**")).collect::<Vec<_>>();
    // (id, messages, flows, keys) of each permission's zenoh rules. Flows are
    // seen from the enforcing node: ingress comes from the subject.
    let grants = |r: &AccessRule| {
        let mut g: Vec<(&str, Vec<&str>, &str, Vec<String>)> = Vec::new();
        if r.subscribe {
            g.push(("subscribe-in", vec!["declare_subscriber"], "ingress", data.clone()));
            // Replies: what a resend cache sends again (on the topic's key).
            g.push(("subscribe-out", vec!["put", "delete", "reply"], "egress", data.clone()));
            g.push((
                "presence-watch-in",
                vec!["declare_liveliness_subscriber", "liveliness_query"],
                "ingress",
                presence.clone(),
            ));
            g.push(("presence-watch-out", vec!["liveliness_token", "reply"], "egress", presence.clone()));
            g.push(("resend-ask-in", vec!["declare_subscriber", "query"], "ingress", resend(&data)));
            g.push(("resend-ask-out", vec!["put", "declare_queryable"], "egress", resend(&data)));
        }
        if r.publish {
            // As anyone in the run, or only as the rule's participants.
            let (own_data, own_presence, own_query) = if r.participants.is_empty() {
                (data.clone(), presence.clone(), query.clone())
            } else {
                let each = |f: &dyn Fn(&str) -> String| r.participants.iter().map(|p| f(p)).collect::<Vec<_>>();
                (
                    each(&|p| format!("{}/{p}/**", topics::run_prefix(run))),
                    each(&|p| topics::presence_key(run, p))
                        .into_iter()
                        .chain(each(&|p| topics::heartbeat_key(run, p)))
                        .collect(),
                    each(&|p| topics::query_key(run, p)),
                )
            };
            let own_resend = resend(&own_data);
            g.push(("publish-in", vec!["put", "delete", "reply"], "ingress", own_data.clone()));
            // A client sends only where it knows of a subscriber.
            g.push(("publish-out", vec!["declare_subscriber"], "egress", own_data));
            g.push(("presence-in", vec!["liveliness_token"], "ingress", own_presence));
            g.push(("serve-in", vec!["declare_queryable", "reply"], "ingress", own_query.clone()));
            g.push(("serve-out", vec!["query"], "egress", own_query));
            g.push(("resend-serve-in", vec!["put", "declare_queryable"], "ingress", own_resend.clone()));
            g.push(("resend-serve-out", vec!["query", "declare_subscriber"], "egress", own_resend));
            // A stage that starts asks the recorder whether the run is
            // under way, and a restarted one what it missed (`rejoin`):
            // recorded messages, so only a subject that may receive them.
            if r.subscribe {
                let recorder = vec![topics::query_key(run, crate::runtime::RECORDER)];
                g.push(("rejoin-ask-in", vec!["query"], "ingress", recorder.clone()));
                g.push(("rejoin-ask-find", vec!["declare_queryable"], "egress", recorder.clone()));
                g.push(("rejoin-ask-out", vec!["reply"], "egress", recorder));
            }
        }
        if r.query {
            g.push(("query-in", vec!["query"], "ingress", query.clone()));
            g.push(("query-find", vec!["declare_queryable"], "egress", query.clone()));
            g.push(("query-out", vec!["reply"], "egress", query.clone()));
        }
        g
    };
    let (mut zrules, mut subjects, mut policies) = (Vec::new(), Vec::new(), Vec::new());
    for (i, r) in rules.iter().enumerate() {
        let subject = format!("subject{}", i + 1);
        let mut s = json!({ "id": subject });
        if !r.users.is_empty() {
            s["usernames"] = json!(r.users);
        }
        if !r.cert_common_names.is_empty() {
            s["cert_common_names"] = json!(r.cert_common_names);
        }
        subjects.push(s);
        let mut ids = Vec::new();
        for (name, messages, flow, keys) in grants(r) {
            let id = format!("rule{}-{name}", i + 1);
            zrules.push(json!({
                "id": id, "messages": messages, "flows": [flow], "permission": "allow", "key_exprs": keys,
            }));
            ids.push(id);
        }
        policies.push(json!({ "rules": ids, "subjects": [subject] }));
    }
    json!({
        "enabled": true,
        "default_permission": "deny",
        "rules": zrules,
        "subjects": subjects,
        "policies": policies,
    })
}

#[cfg(test)]
mod tests {
    #![allow(clippy::unwrap_used)]
    use super::*;

    fn subscriber(user: &str) -> AccessRule {
        AccessRule {
            users: vec![user.into()],
            cert_common_names: vec![],
            subscribe: true,
            publish: false,
            participants: vec![],
            query: false,
        }
    }

    #[test]
    fn a_viewer_may_receive_but_not_publish() {
        let acl = access_control("r", &[subscriber("viewer")]);
        let text = acl.to_string();
        assert!(text.contains("\"declare_subscriber\"") && text.contains("newton/r/**"));
        for rule in acl["rules"].as_array().unwrap() {
            let ingress = rule["flows"][0] == "ingress";
            let put = rule["messages"].as_array().unwrap().iter().any(|m| m == "put");
            assert!(!(ingress && put), "a viewer may not publish: {rule}");
        }
        // The config zenoh reads accepts it.
        let mut z = zenoh::Config::default();
        z.insert_json5("access_control", &text).unwrap();
    }

    /// A rule with `participants` lets its user publish, announce itself
    /// and serve queries only as them; subscribing stays run-wide.
    #[test]
    fn a_stage_publishes_only_as_itself() {
        let rule = AccessRule { publish: true, participants: vec!["trainer.2".into()], ..subscriber("trainer.2") };
        let acl = access_control("r", &[rule]);
        let keys = |id: &str| {
            let rule = acl["rules"].as_array().unwrap().iter().find(|r| r["id"] == format!("rule1-{id}")).unwrap();
            rule["key_exprs"].as_array().unwrap().iter().map(|k| k.as_str().unwrap().to_string()).collect::<Vec<_>>()
        };
        assert_eq!(keys("publish-in"), ["newton/r/trainer.2/**"]);
        assert_eq!(keys("publish-out"), ["newton/r/trainer.2/**"]);
        assert_eq!(keys("presence-in"), ["newton-presence/r/trainer.2", "newton-heartbeat/r/trainer.2"]);
        assert_eq!(keys("serve-in"), ["newton-query/r/trainer.2"]);
        assert_eq!(keys("subscribe-in"), ["newton/r/**"]);
        assert_eq!(keys("resend-serve-in"), ["newton/r/trainer.2/**/@adv/**"]);
        assert_eq!(keys("resend-ask-in"), ["newton/r/**/@adv/**"]);
        assert_eq!(keys("rejoin-ask-in"), ["newton-query/r/recorder"]);
        let mut z = zenoh::Config::default();
        z.insert_json5("access_control", &acl.to_string()).unwrap();
        // Refused: participants without publish, and a name that is a pattern.
        let e = validate(None, None, &[AccessRule { participants: vec!["tracker".into()], ..subscriber("u") }]);
        assert!(e.unwrap_err().to_string().contains("limits `publish`"));
        let rule = AccessRule { publish: true, participants: vec!["tracker/**".into()], ..subscriber("u") };
        assert!(validate(None, None, &[rule]).unwrap_err().to_string().contains("`tracker/**` is not a participant"));
    }

    #[test]
    fn half_a_pair_is_refused_with_its_key() {
        let tls =
            TlsConfig { root_ca: "ca.pem".into(), certificate: Some("c.pem".into()), private_key: None, mutual: false };
        let e = validate(Some(&tls), None, &[])
            .unwrap_err()
            .locate("[bus.tls]\nroot_ca = \"ca.pem\"\ncertificate = \"c.pem\"\n")
            .to_string();
        assert!(e.contains("bus.tls.certificate") && e.contains("line 3"), "{e}");
        let rule = AccessRule { subscribe: false, ..subscriber("u") };
        let e = validate(None, None, &[rule]).unwrap_err().to_string();
        assert!(e.contains("allows nothing"), "{e}");
    }
}
