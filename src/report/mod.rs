//! `pacl report`: tables of evaluated runs and the paper's analysis figures.

pub mod figures;
pub mod table;
