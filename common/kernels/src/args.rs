//! Arguments from Python: numpy arrays read through their C struct, and scalars.
//!
//! numpy's array object starts with the same fields in every release since 1.7 (data,
//! dimensions, strides, descriptor, flags), and a descriptor's type number sits at the same
//! offset in numpy 1 and 2; reading them directly costs nanoseconds where a buffer request
//! or ctypes costs microseconds, which matters for the many small calls of a small tile.
//! Every array is checked (type, dimensions, dtype, contiguity where the kernel needs it,
//! writeable where it writes) and a mismatch raises TypeError naming the argument.

use pyo3_ffi::*;
use std::ffi::{c_char, c_int, CString};
use std::sync::atomic::{AtomicPtr, Ordering};

pub static NDARRAY: AtomicPtr<PyTypeObject> = AtomicPtr::new(std::ptr::null_mut());

#[repr(C)]
struct ArrayFields {
    ob_base: PyObject,
    data: *mut u8,
    nd: c_int,
    dimensions: *const isize,
    strides: *const isize,
    base: *mut PyObject,
    descr: *const DescrFields,
    flags: c_int,
}

#[repr(C)]
struct DescrFields {
    ob_base: PyObject,
    typeobj: *mut PyTypeObject,
    kind: c_char,
    type_: c_char,
    byteorder: c_char,
    former_flags: c_char,
    type_num: c_int,
}

const C_CONTIGUOUS: c_int = 0x0001;
const ALIGNED: c_int = 0x0100;
const WRITEABLE: c_int = 0x0400;

/// numpy type numbers: float64, float32, either of them (`Real`: a sweep's lane storage),
/// and the int64 and int8 that index arrays use.
#[derive(Clone, Copy, PartialEq)]
pub enum Dtype {
    F64,
    F32,
    Real,
    I64,
    I8,
}

const FLOAT32: c_int = 11;
const FLOAT64: c_int = 12;

impl Dtype {
    fn accepts(self, type_num: c_int) -> bool {
        match self {
            Dtype::F64 => type_num == FLOAT64,
            Dtype::F32 => type_num == FLOAT32,
            Dtype::Real => type_num == FLOAT64 || type_num == FLOAT32,
            Dtype::I64 => type_num == 7 || type_num == 9,
            Dtype::I8 => type_num == 1,
        }
    }

    fn name(self) -> &'static str {
        match self {
            Dtype::F64 => "float64",
            Dtype::F32 => "float32",
            Dtype::Real => "float64 or float32",
            Dtype::I64 => "int64",
            Dtype::I8 => "int8",
        }
    }

    /// The dtype of a float array's elements: float32 or float64.
    pub fn of_floats(float32: bool) -> Dtype {
        if float32 {
            Dtype::F32
        } else {
            Dtype::F64
        }
    }
}

pub type Fail = ();

pub unsafe fn raise(kind: *mut PyObject, message: String) -> Fail {
    let text = CString::new(message).unwrap_or_default();
    PyErr_SetString(kind, text.as_ptr());
}

/// A checked view of one array argument: its data, shape and strides (in elements).
#[derive(Clone, Copy)]
pub struct Array {
    pub data: *mut u8,
    pub shape: [isize; 3],
    pub strides: [isize; 3],
    /// Its elements are float32 (a `Real` array may be either).
    pub float32: bool,
}

impl Array {
    #[inline(always)]
    pub fn len(&self) -> isize {
        self.shape[0]
    }

    #[inline(always)]
    pub fn f64(&self) -> *mut f64 {
        self.data as *mut f64
    }

    #[inline(always)]
    pub fn i64(&self) -> *const i64 {
        self.data as *const i64
    }

    /// Element (i, j) of a 2-D float64 array, by its strides.
    #[inline(always)]
    pub unsafe fn at2(&self, i: isize, j: isize) -> *mut f64 {
        self.at2_of::<f64>(i, j)
    }

    /// Element (i, j) of a 2-D array of `T` (a lane storage's float32 or float64).
    #[inline(always)]
    pub unsafe fn at2_of<T>(&self, i: isize, j: isize) -> *mut T {
        (self.data as *mut T).offset(i * self.strides[0] + j * self.strides[1])
    }
}

pub struct Args {
    pub function: &'static str,
    pub items: *mut *mut PyObject,
    pub count: isize,
}

impl Args {
    pub unsafe fn new(
        function: &'static str,
        items: *mut *mut PyObject,
        count: isize,
        expected: isize,
    ) -> Result<Args, Fail> {
        if count != expected {
            return Err(raise(
                PyExc_TypeError,
                format!("{function}() takes {expected} arguments, {count} given"),
            ));
        }
        Ok(Args {
            function,
            items,
            count,
        })
    }

    unsafe fn item(&self, at: isize) -> *mut PyObject {
        debug_assert!(at < self.count);
        *self.items.offset(at)
    }

    /// Argument `at` as an array of `ndim` dimensions and `dtype`; `contiguous`: C order
    /// required; `writeable`: the kernel writes it.
    pub unsafe fn array(
        &self,
        at: isize,
        name: &str,
        ndim: c_int,
        dtype: Dtype,
        contiguous: bool,
        writeable: bool,
    ) -> Result<Array, Fail> {
        let object = self.item(at);
        let ndarray = NDARRAY.load(Ordering::Relaxed);
        let function = self.function;
        if ndarray.is_null() || PyObject_TypeCheck(object, ndarray) == 0 {
            return Err(raise(
                PyExc_TypeError,
                format!("{function}(): {name} must be a numpy array"),
            ));
        }
        let fields = &*(object as *const ArrayFields);
        let type_num = (*fields.descr).type_num;
        let flags = fields.flags;
        let problem = if fields.nd != ndim {
            Some(format!("{ndim}-D, not {}-D", fields.nd))
        } else if !dtype.accepts(type_num) {
            Some(format!("of dtype {}", dtype.name()))
        } else if flags & ALIGNED == 0 {
            Some("aligned".to_string())
        } else if contiguous && flags & C_CONTIGUOUS == 0 {
            Some("C-contiguous".to_string())
        } else if writeable && flags & WRITEABLE == 0 {
            Some("writeable".to_string())
        } else {
            None
        };
        if let Some(what) = problem {
            return Err(raise(
                PyExc_TypeError,
                format!("{function}(): {name} must be {what}"),
            ));
        }
        let float32 = type_num == FLOAT32;
        let item = match dtype {
            Dtype::I8 => 1,
            _ if float32 => 4, // a float array's dtype was checked above
            _ => 8,
        };
        let mut view = Array {
            data: fields.data,
            shape: [1; 3],
            strides: [0; 3],
            float32,
        };
        for d in 0..ndim as usize {
            view.shape[d] = *fields.dimensions.add(d);
            let stride = *fields.strides.add(d);
            if stride % item != 0 {
                return Err(raise(
                    PyExc_TypeError,
                    format!("{function}(): {name} has odd strides"),
                ));
            }
            view.strides[d] = stride / item;
        }
        Ok(view)
    }

    pub unsafe fn int(&self, at: isize, name: &str) -> Result<isize, Fail> {
        let value = PyLong_AsSsize_t(self.item(at));
        if value == -1 && !PyErr_Occurred().is_null() {
            PyErr_Clear();
            let function = self.function;
            return Err(raise(
                PyExc_TypeError,
                format!("{function}(): {name} must be an int"),
            ));
        }
        Ok(value)
    }

    pub unsafe fn float(&self, at: isize, name: &str) -> Result<f64, Fail> {
        let value = PyFloat_AsDouble(self.item(at));
        if value == -1.0 && !PyErr_Occurred().is_null() {
            PyErr_Clear();
            let function = self.function;
            return Err(raise(
                PyExc_TypeError,
                format!("{function}(): {name} must be a float"),
            ));
        }
        Ok(value)
    }

    pub unsafe fn flag(&self, at: isize, name: &str) -> Result<bool, Fail> {
        match PyObject_IsTrue(self.item(at)) {
            -1 => {
                PyErr_Clear();
                let function = self.function;
                Err(raise(
                    PyExc_TypeError,
                    format!("{function}(): {name} must be a bool"),
                ))
            }
            value => Ok(value == 1),
        }
    }

    /// Fails unless `condition`, with `message` as a ValueError.
    pub unsafe fn require(&self, condition: bool, message: &str) -> Result<(), Fail> {
        if condition {
            Ok(())
        } else {
            let function = self.function;
            Err(raise(PyExc_ValueError, format!("{function}(): {message}")))
        }
    }
}

/// Runs `work` without the GIL, so other threads run Python meanwhile.
pub unsafe fn without_gil<T>(work: impl FnOnce() -> T) -> T {
    let state = PyEval_SaveThread();
    let result = work();
    PyEval_RestoreThread(state);
    result
}
