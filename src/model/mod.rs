//! Pure tensor code.
