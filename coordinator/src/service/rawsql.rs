//! The hot paths straight through SQLite's C API, on the pool's own connection (sqlx's `lock_handle`): the bulk
//! reads at start-up and the writer's commits. Rebuilding a million-job scheduler reads a few million rows; sqlx
//! copies every value of every row and hands each row to the async side from its worker thread, which made the
//! reads about 7x slower than the scan itself (18 s against 2.5 s for the jobs). The writer's multi-row INSERTs
//! through sqlx were parsed anew on every commit (a quarter of the coordinator's CPU at 16,000 completions/s was
//! `sqlite3_prepare` and `sqlite3_step` of them); here each table has one single-row statement per commit, bound
//! without copies. Migrations, the checkpointer and the small reads stay on sqlx.

use crate::service::error::StoreError;
use libsqlite3_sys as ffi;
use std::ffi::CStr;
use std::marker::PhantomData;
use std::ptr::{self, NonNull};

/// One prepared statement, stepped row by row; columns are borrowed from SQLite until the next step.
pub struct RawQuery<'c> {
    db: NonNull<ffi::sqlite3>,
    stmt: NonNull<ffi::sqlite3_stmt>,
    sql: &'static str,
    _conn: PhantomData<&'c mut ()>,
}

fn error(db: NonNull<ffi::sqlite3>, code: i32, sql: &str) -> StoreError {
    // SAFETY: the connection is open; sqlite3_errmsg returns a NUL-terminated string it owns.
    let (msg, ext, os) = unsafe {
        (
            CStr::from_ptr(ffi::sqlite3_errmsg(db.as_ptr()))
                .to_string_lossy()
                .into_owned(),
            ffi::sqlite3_extended_errcode(db.as_ptr()),
            ffi::sqlite3_system_errno(db.as_ptr()),
        )
    };
    StoreError::Raw {
        code: if ext != 0 { ext } else { code },
        os_errno: os,
        message: format!("{msg} (in `{sql}`)"),
    }
}

/// Runs statements without results (`BEGIN IMMEDIATE`, `COMMIT`, `ROLLBACK`).
pub fn exec(db: NonNull<ffi::sqlite3>, sql: &'static str) -> Result<(), StoreError> {
    let mut q = RawQuery::prepare(db, sql)?;
    while q.step()? {}
    Ok(())
}

/// Whether a transaction is open on the connection.
pub fn in_transaction(db: NonNull<ffi::sqlite3>) -> bool {
    // SAFETY: the connection is open and held by the caller.
    unsafe { ffi::sqlite3_get_autocommit(db.as_ptr()) == 0 }
}

/// A value bound to a statement parameter. Text is bound without a copy (SQLITE_STATIC): the caller's rows outlive
/// the statement's use of them, since [`RawQuery::insert`] clears its bindings before it returns.
pub trait SqlValue {
    /// # Safety
    /// `stmt` is live and `i` a parameter index; `self` stays valid until the bindings are cleared.
    unsafe fn bind_to(&self, stmt: *mut ffi::sqlite3_stmt, i: i32) -> i32;
}

impl SqlValue for i64 {
    unsafe fn bind_to(&self, stmt: *mut ffi::sqlite3_stmt, i: i32) -> i32 {
        unsafe { ffi::sqlite3_bind_int64(stmt, i, *self) }
    }
}
impl SqlValue for f64 {
    unsafe fn bind_to(&self, stmt: *mut ffi::sqlite3_stmt, i: i32) -> i32 {
        unsafe { ffi::sqlite3_bind_double(stmt, i, *self) }
    }
}
impl SqlValue for bool {
    unsafe fn bind_to(&self, stmt: *mut ffi::sqlite3_stmt, i: i32) -> i32 {
        unsafe { ffi::sqlite3_bind_int64(stmt, i, i64::from(*self)) }
    }
}
impl SqlValue for str {
    unsafe fn bind_to(&self, stmt: *mut ffi::sqlite3_stmt, i: i32) -> i32 {
        unsafe {
            ffi::sqlite3_bind_text(
                stmt,
                i,
                self.as_ptr().cast(),
                self.len() as i32,
                ffi::SQLITE_STATIC(),
            )
        }
    }
}
impl SqlValue for String {
    unsafe fn bind_to(&self, stmt: *mut ffi::sqlite3_stmt, i: i32) -> i32 {
        unsafe { self.as_str().bind_to(stmt, i) }
    }
}
impl<T: SqlValue + ?Sized> SqlValue for &T {
    unsafe fn bind_to(&self, stmt: *mut ffi::sqlite3_stmt, i: i32) -> i32 {
        unsafe { (**self).bind_to(stmt, i) }
    }
}
impl<T: SqlValue> SqlValue for Option<T> {
    unsafe fn bind_to(&self, stmt: *mut ffi::sqlite3_stmt, i: i32) -> i32 {
        match self {
            Some(v) => unsafe { v.bind_to(stmt, i) },
            None => unsafe { ffi::sqlite3_bind_null(stmt, i) },
        }
    }
}

impl<'c> RawQuery<'c> {
    /// Prepares `sql` on `db`, which the caller holds locked (`LockedSqliteHandle`) for `'c`.
    pub fn prepare(db: NonNull<ffi::sqlite3>, sql: &'static str) -> Result<Self, StoreError> {
        let mut stmt = ptr::null_mut();
        // SAFETY: db is an open connection held exclusively by the caller; sql outlives the call.
        let rc = unsafe {
            ffi::sqlite3_prepare_v2(
                db.as_ptr(),
                sql.as_ptr().cast(),
                sql.len() as i32,
                &mut stmt,
                ptr::null_mut(),
            )
        };
        match NonNull::new(stmt) {
            Some(stmt) if rc == ffi::SQLITE_OK => Ok(RawQuery {
                db,
                stmt,
                sql,
                _conn: PhantomData,
            }),
            _ => Err(error(db, rc, sql)),
        }
    }

    /// Binds text to parameter `i` (1-based); SQLite copies it.
    pub fn bind_text(&mut self, i: i32, v: &str) -> Result<(), StoreError> {
        // SAFETY: the statement is live; SQLITE_TRANSIENT makes SQLite copy the bytes before returning.
        let rc = unsafe {
            ffi::sqlite3_bind_text(
                self.stmt.as_ptr(),
                i,
                v.as_ptr().cast(),
                v.len() as i32,
                ffi::SQLITE_TRANSIENT(),
            )
        };
        if rc == ffi::SQLITE_OK {
            Ok(())
        } else {
            Err(error(self.db, rc, self.sql))
        }
    }

    /// Runs the statement once with `values` bound to its parameters in order (an INSERT: no rows back), then
    /// resets it and clears the bindings for the next row.
    pub fn insert(&mut self, values: &[&dyn SqlValue]) -> Result<(), StoreError> {
        let st = self.stmt.as_ptr();
        for (i, v) in values.iter().enumerate() {
            // SAFETY: the statement is live; `values` outlive this call, and the bindings are cleared below.
            let rc = unsafe { v.bind_to(st, i as i32 + 1) };
            if rc != ffi::SQLITE_OK {
                return Err(self.finish_row(rc));
            }
        }
        // SAFETY: as in `step`.
        let rc = unsafe { ffi::sqlite3_step(st) };
        if rc != ffi::SQLITE_DONE && rc != ffi::SQLITE_ROW {
            return Err(self.finish_row(rc));
        }
        // SAFETY: the statement is live; reset keeps it prepared, clear_bindings drops the borrowed text.
        unsafe {
            ffi::sqlite3_reset(st);
            ffi::sqlite3_clear_bindings(st);
        }
        Ok(())
    }

    fn finish_row(&mut self, rc: i32) -> StoreError {
        let e = error(self.db, rc, self.sql);
        // SAFETY: as in `insert`.
        unsafe {
            ffi::sqlite3_reset(self.stmt.as_ptr());
            ffi::sqlite3_clear_bindings(self.stmt.as_ptr());
        }
        e
    }

    /// Moves to the next row: `true` while there is one.
    pub fn step(&mut self) -> Result<bool, StoreError> {
        // SAFETY: the statement is live and only used from this thread while the connection is locked.
        match unsafe { ffi::sqlite3_step(self.stmt.as_ptr()) } {
            ffi::SQLITE_ROW => Ok(true),
            ffi::SQLITE_DONE => Ok(false),
            rc => Err(error(self.db, rc, self.sql)),
        }
    }

    fn is_null(&self, col: i32) -> bool {
        // SAFETY: a row is current (callers read columns only after `step` returned true).
        unsafe { ffi::sqlite3_column_type(self.stmt.as_ptr(), col) == ffi::SQLITE_NULL }
    }

    /// A text column (NULL reads as None); invalid UTF-8 is a corrupt row of `table`.
    pub fn opt_text(&self, col: i32, table: &'static str) -> Result<Option<&str>, StoreError> {
        if self.is_null(col) {
            return Ok(None);
        }
        // SAFETY: column_text returns a pointer valid until the next step or finalize, which need `&mut self`;
        // column_bytes after column_text gives its length in bytes.
        let bytes = unsafe {
            let p = ffi::sqlite3_column_text(self.stmt.as_ptr(), col);
            let n = ffi::sqlite3_column_bytes(self.stmt.as_ptr(), col);
            if p.is_null() {
                &[][..]
            } else {
                std::slice::from_raw_parts(p, n.max(0) as usize)
            }
        };
        std::str::from_utf8(bytes)
            .map(Some)
            .map_err(|e| StoreError::Corrupt {
                table,
                detail: format!("column {col} is not UTF-8: {e}"),
            })
    }

    /// A text column that must not be NULL.
    pub fn text(&self, col: i32, table: &'static str) -> Result<&str, StoreError> {
        self.opt_text(col, table)?
            .ok_or_else(|| StoreError::Corrupt {
                table,
                detail: format!("column {col} is NULL"),
            })
    }

    pub fn opt_int(&self, col: i32) -> Option<i64> {
        // SAFETY: as in `is_null`.
        (!self.is_null(col)).then(|| unsafe { ffi::sqlite3_column_int64(self.stmt.as_ptr(), col) })
    }

    pub fn int(&self, col: i32) -> i64 {
        self.opt_int(col).unwrap_or(0)
    }

    pub fn real(&self, col: i32) -> f64 {
        // SAFETY: as in `is_null`.
        unsafe { ffi::sqlite3_column_double(self.stmt.as_ptr(), col) }
    }
}

impl Drop for RawQuery<'_> {
    fn drop(&mut self) {
        // SAFETY: the statement was prepared by us and is finalized once.
        unsafe {
            ffi::sqlite3_finalize(self.stmt.as_ptr());
        }
    }
}
