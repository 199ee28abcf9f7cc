//! Sans-IO codecs for the star tracker wire protocols specified beside this crate in `protocols/`.
