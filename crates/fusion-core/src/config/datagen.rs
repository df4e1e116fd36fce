//! Configuration of `datagen`.
