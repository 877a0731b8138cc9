use axum::extract::{FromRequestParts, Request, State};
use axum::http::request::Parts;
use axum::middleware::Next;
use axum::response::{IntoResponse, Response};
use portal_protocol::Role;
use portal_store::User;

use crate::context::RequestContext;
use crate::error::AppError;

/// Who may call a route. Every route in the table declares one; the router enforces it, so a
/// handler cannot forget to.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Access {
    /// Anyone, signed in or not.
    Public,
    /// Signed-in users whose role is at least this one.
    Role(Role),
    /// Robot workers presenting a robot token (never users).
    Robot,
}

impl Access {
    pub const SIGNED_IN: Access = Access::Role(Role::Researcher);
    pub const OPERATOR: Access = Access::Role(Role::Operator);
    pub const ADMIN: Access = Access::Role(Role::Admin);

    /// Whether a user with `role` (`None`: anonymous) may call the route.
    pub fn allows(self, role: Option<Role>) -> bool {
        match (self, role) {
            (Access::Public, _) => true,
            (Access::Role(min), Some(r)) => r >= min,
            (Access::Role(_), None) | (Access::Robot, _) => false,
        }
    }
}

/// Route middleware built from the route table's `Access`.
pub async fn require(State(access): State<Access>, req: Request, next: Next) -> Response {
    let ctx = req.extensions().get::<RequestContext>();
    let role = ctx.and_then(|c| c.user()).map(|u| u.role);
    let is_robot = ctx.is_some_and(|c| c.robot().is_some());
    if access.allows(role) || (access == Access::Robot && is_robot) {
        return next.run(req).await;
    }
    match (access, role) {
        (Access::Robot, _) => AppError::Unauthorized("this needs a robot token".into()),
        (Access::Role(_), None) => AppError::Unauthorized("sign in (or send an API token) to use this".into()),
        (Access::Role(min), Some(_)) => AppError::Forbidden(format!("this needs the {min} role")),
        (Access::Public, _) => unreachable!("public routes are always allowed"),
    }
    .into_response()
}

/// The signed-in user; rejects with 401 when there is none.
pub struct CurrentUser(pub User);

impl<S: Send + Sync> FromRequestParts<S> for CurrentUser {
    type Rejection = AppError;

    async fn from_request_parts(parts: &mut Parts, _: &S) -> Result<Self, Self::Rejection> {
        parts
            .extensions
            .get::<RequestContext>()
            .and_then(|c| c.user().cloned())
            .map(CurrentUser)
            .ok_or_else(|| AppError::Unauthorized("sign in required".into()))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn role_hierarchy() {
        assert!(Access::Public.allows(None));
        assert!(!Access::SIGNED_IN.allows(None));
        assert!(Access::SIGNED_IN.allows(Some(Role::Researcher)));
        assert!(!Access::OPERATOR.allows(Some(Role::Researcher)));
        assert!(Access::OPERATOR.allows(Some(Role::Admin)));
        assert!(!Access::ADMIN.allows(Some(Role::Operator)));
    }
}
