//! PNG reading and writing for the offline tools.
