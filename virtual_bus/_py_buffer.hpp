// A Python buffer held for the length of a call (shared by the compiled modules of virtual_bus).
#pragma once

#include <Python.h>

#include <cstdint>
#include <cstring>

namespace {

// A C-contiguous buffer, released on scope exit: float64 values (get) or bytes (bytes).
class Buffer {
 public:
  Buffer() = default;
  Buffer(const Buffer&) = delete;
  Buffer& operator=(const Buffer&) = delete;
  ~Buffer() {
    if (held_) PyBuffer_Release(&view_);
  }

  // float64 with exactly `count` values (any number if count < 0), writable if asked.
  bool get(PyObject* obj, const char* name, Py_ssize_t count, bool writable) {
    if (!hold(obj, writable, true)) return false;
    if (view_.itemsize != 8 || view_.format == nullptr || std::strcmp(view_.format, "d") != 0) {
      PyErr_Format(PyExc_ValueError, "%s must be float64", name);
      return false;
    }
    if (count >= 0 && view_.len != count * 8) {
      PyErr_Format(PyExc_ValueError, "%s must have %zd values, got %zd", name, count, view_.len / 8);
      return false;
    }
    return true;
  }

  bool bytes(PyObject* obj, bool writable) { return hold(obj, writable, false); }

  double* data() const { return static_cast<double*>(view_.buf); }
  std::uint8_t* raw() const { return static_cast<std::uint8_t*>(view_.buf); }
  Py_ssize_t size() const { return view_.len / 8; }
  Py_ssize_t len() const { return view_.len; }

 private:
  bool hold(PyObject* obj, bool writable, bool format) {
    const int flags = PyBUF_C_CONTIGUOUS | (format ? PyBUF_FORMAT : 0) | (writable ? PyBUF_WRITABLE : 0);
    if (PyObject_GetBuffer(obj, &view_, flags) != 0) return false;
    held_ = true;
    return true;
  }

  Py_buffer view_{};
  bool held_ = false;
};

}  // namespace
