//! The rolling memory: a page pool that holds every layer's KV cache ([`arena`]), the split of
//! the total token budget across layers ([`budget`]), and the key-diversity eviction that keeps
//! each layer within its share ([`evict`]).

pub mod arena;
pub mod budget;
pub mod evict;

pub use arena::{kv_arena_bytes, KvArena, KvDtype, PAGE_TOKENS};
pub use budget::layer_budgets;
