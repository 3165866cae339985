//! The one error type of input processing. Its message is shown to API users as is, so every
//! constructor site names the camera, field or file and says what was expected and what was found.

use std::fmt;

/// A bad input or unusable asset, described for the person who sent or shipped it.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct PreprocessError(
    /// The whole message, shown to the user as is.
    pub String,
);

impl PreprocessError {
    /// An error with this message (which names the input at fault).
    pub fn new(message: impl Into<String>) -> Self {
        Self(message.into())
    }

    /// The message, without any prefix.
    pub fn message(&self) -> &str {
        &self.0
    }
}

impl fmt::Display for PreprocessError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(&self.0)
    }
}

impl std::error::Error for PreprocessError {}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn display_is_the_message_alone() {
        let e = PreprocessError::new("camera `base_0_rgb`: expected 3 bytes, found 2");
        assert_eq!(
            e.to_string(),
            "camera `base_0_rgb`: expected 3 bytes, found 2"
        );
        assert_eq!(e.message(), e.0);
        let boxed: Box<dyn std::error::Error> = Box::new(e);
        assert!(boxed.to_string().contains("base_0_rgb"));
    }
}
