//! A panic contained at a boundary (a request's work in the model worker, one decoder step):
//! what it said, for the error that takes its place.

use std::any::Any;

/// The text a panic was raised with.
pub fn payload_message(payload: &(dyn Any + Send)) -> String {
    if let Some(s) = payload.downcast_ref::<&str>() {
        s.to_string()
    } else if let Some(s) = payload.downcast_ref::<String>() {
        s.clone()
    } else {
        "a non-string panic payload".into()
    }
}
