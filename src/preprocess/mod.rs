//! Inputs and outputs around the model.
