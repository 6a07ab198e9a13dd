//! A conversation: messages whose content is a list of text and media parts, in the order the caller
//! gave them. Media are referenced, not decoded: the prompt only needs each part's kind.

/// One content part of a message.
#[derive(Debug, Clone, PartialEq)]
pub enum Part<M = ()> {
    Text(String),
    Image(M),
    Audio(M),
    Video(M),
}

impl<M> Part<M> {
    pub fn kind(&self) -> PartKind {
        match self {
            Part::Text(_) => PartKind::Text,
            Part::Image(_) => PartKind::Image,
            Part::Audio(_) => PartKind::Audio,
            Part::Video(_) => PartKind::Video,
        }
    }
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum PartKind {
    Text,
    Image,
    Audio,
    Video,
}

#[derive(Debug, Clone, PartialEq)]
pub struct Message<M = ()> {
    pub role: String,
    pub parts: Vec<Part<M>>,
}

impl<M> Message<M> {
    pub fn text(role: &str, text: impl Into<String>) -> Self {
        Self {
            role: role.to_string(),
            parts: vec![Part::Text(text.into())],
        }
    }
}
