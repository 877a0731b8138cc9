//! The Store contract, run against whichever backend the suite targets.

use portal_protocol::Role;
use portal_store::{AuditActor, NewSession, NewUser, Store, StoreError, now_millis};

use crate::harness::*;

async fn open() -> (tempfile::TempDir, std::sync::Arc<dyn Store>) {
    let dir = tempfile::tempdir().unwrap();
    let db = test_database(dir.path()).await;
    let store = portal_store::open(&db).await.unwrap();
    (dir, store)
}

fn new_user(email: &str, role: Role) -> NewUser {
    NewUser { email: email.into(), display_name: email.into(), password_hash: "$argon2id$x".into(), role }
}

#[tokio::test]
async fn users_are_unique_by_email() {
    let (_d, s) = open().await;
    assert_eq!(s.backend(), if on_postgres() { "postgres" } else { "sqlite" });
    let a = s.create_user(new_user("a@x.org", Role::Researcher), None).await.unwrap();
    assert_eq!(s.user(a.id).await.unwrap().unwrap(), a);
    match s.create_user(new_user("a@x.org", Role::Admin), None).await {
        Err(StoreError::Conflict(m)) => assert!(m.contains("already exists")),
        other => panic!("expected a conflict, got {other:?}"),
    }
    assert_eq!(s.list_users().await.unwrap().len(), 1);
    assert!(s.user(9999).await.unwrap().is_none());
    assert!(s.credentials_by_email("nobody@x.org").await.unwrap().is_none());
    assert_eq!(s.credentials_by_email("a@x.org").await.unwrap().unwrap().password_hash, "$argon2id$x");
}

#[tokio::test]
async fn sessions_expire_and_die_with_their_user() {
    let (_d, s) = open().await;
    let u = s.create_user(new_user("s@x.org", Role::Researcher), None).await.unwrap();
    let now = now_millis();
    for (hash, expires) in [("live", now + 60_000), ("dead", now - 1)] {
        s.create_session(NewSession {
            token_hash: hash.into(),
            user_id: u.id,
            csrf_token: "c".into(),
            created_at: now,
            expires_at: expires,
        })
        .await
        .unwrap();
    }
    assert!(s.session("live", now).await.unwrap().is_some());
    assert!(s.session("dead", now).await.unwrap().is_none());
    assert_eq!(s.purge_expired_sessions(now).await.unwrap(), 1);
    let admin = s.create_user(new_user("adm@x.org", Role::Admin), None).await.unwrap();
    s.set_user_disabled(AuditActor::user(admin.id), u.id, true).await.unwrap();
    assert!(s.session("live", now).await.unwrap().is_none());
}

#[tokio::test]
async fn concurrent_demotions_keep_one_admin() {
    let (_d, s) = open().await;
    let a = s.create_user(new_user("a1@x.org", Role::Admin), None).await.unwrap();
    let b = s.create_user(new_user("a2@x.org", Role::Admin), None).await.unwrap();
    // Each admin demotes the other at the same moment: exactly one may succeed.
    let (r1, r2) = tokio::join!(
        s.set_user_role(AuditActor::user(a.id), b.id, Role::Researcher),
        s.set_user_role(AuditActor::user(b.id), a.id, Role::Researcher),
    );
    let ok = [r1.is_ok(), r2.is_ok()].iter().filter(|x| **x).count();
    assert_eq!(ok, 1, "{r1:?} {r2:?}");
    let admins = s.list_users().await.unwrap().into_iter().filter(|u| u.role == Role::Admin).count();
    assert_eq!(admins, 1);
    assert_eq!(s.audit_log(10).await.unwrap().len(), 1, "only the change that happened is audited");
}

#[tokio::test]
async fn refused_changes_write_nothing() {
    let (_d, s) = open().await;
    let a = s.create_user(new_user("solo@x.org", Role::Admin), None).await.unwrap();
    assert!(matches!(s.set_user_role(AuditActor::user(a.id), a.id, Role::Operator).await, Err(StoreError::LastAdmin)));
    assert!(matches!(s.set_user_disabled(AuditActor::user(a.id), 12345, true).await, Err(StoreError::NotFound(_))));
    assert!(s.audit_log(10).await.unwrap().is_empty());
    assert_eq!(s.user(a.id).await.unwrap().unwrap().role, Role::Admin);
}
