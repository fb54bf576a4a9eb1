// Compiled per-frame work of the emulated MIT motors (virtual_bus.mit_device.MitDeviceGroup).
//
// Why: in the realtime MIT plant every command frame is answered at once, three per control
// cycle, and in Python the per-frame work (the firmware law for the held torques, publishing
// the arm's state to the motors, decoding the command, encoding the reply, building a message)
// was most of the plant's CPU, which the hub and the controller share at 1-1.6 kHz. Here it is
// the same arithmetic on the group's own state arrays: the Python code of MitDeviceGroup reads
// and writes the same arrays, so there is one state and two ways through it, which agree bit for
// bit (tests/test_mit_native.py).
//
// Arrays (C-contiguous float64; errors raise ValueError):
//   consts: n × NC, per motor (mit_device.CONST_COLUMNS): motor_id, master_id, direction, gear_ratio,
//           p/v/t/kp/kd lo and hi, reply length, flavour (0 CubeMars, 1 Damiao), the two
//           temperature bytes of 8-byte replies.
//   state:  n × NF, per motor (mit_device.STATE_COLUMNS): motor_mode, fault, tripped, in_round,
//           p_des, v_des, kp, kd, t_ff, last_cmd, zero_offset, p_raw, v.
// Functions:
//   torques(consts, state, out) -> None          joint-side torques the motors apply now
//   publish(consts, state, q, dq) -> None        the arm's joint-side state, as the motors read it
//   command(consts, state, i, data, now, fd, out) -> int
//       motor i gets the 8 bytes `data`. A plain command while in motor mode is applied and its
//       reply written to `out` as a SocketCAN can_frame (16 bytes) or canfd_frame (72 bytes);
//       returns that size, plus ROUND_COMPLETE (0x10000) when it completed a command round.
//       Anything else (a special frame, another length, a motor not in motor mode, a state
//       that is not finite) returns 0 and changes nothing: MitDeviceGroup's Python handles it.
#define PY_SSIZE_T_CLEAN
#include <Python.h>

#include <cmath>
#include <cstdint>
#include <cstring>

#include "_mit_motors.hpp"
#include "_py_buffer.hpp"

namespace {

using namespace mit;

// n motors: from consts (n × NC); state must then be n × NF.
bool group_arrays(PyObject* consts_obj, PyObject* state_obj, Buffer& consts, Buffer& state, Py_ssize_t& n) {
  if (PyObject_CheckBuffer(consts_obj) == 0) {
    PyErr_SetString(PyExc_TypeError, "consts must be a float64 array");
    return false;
  }
  Py_buffer probe;
  if (PyObject_GetBuffer(consts_obj, &probe, PyBUF_C_CONTIGUOUS) != 0) return false;
  const Py_ssize_t len = probe.len;
  PyBuffer_Release(&probe);
  if (len <= 0 || len % (NC * 8) != 0) {
    PyErr_Format(PyExc_ValueError, "consts must have %d values per motor", static_cast<int>(NC));
    return false;
  }
  n = len / (NC * 8);
  return consts.get(consts_obj, "consts", n * NC, false) && state.get(state_obj, "state", n * NF, true);
}

PyObject* py_torques(PyObject*, PyObject* const* args, Py_ssize_t nargs) {
  if (nargs != 3) {
    PyErr_SetString(PyExc_TypeError, "torques(consts, state, out)");
    return nullptr;
  }
  Buffer consts, state, out;
  Py_ssize_t n = 0;
  if (!group_arrays(args[0], args[1], consts, state, n) || !out.get(args[2], "out", n, true)) return nullptr;
  for (Py_ssize_t i = 0; i < n; ++i) out.data()[i] = joint_torque(consts.data() + i * NC, state.data() + i * NF);
  Py_RETURN_NONE;
}

PyObject* py_publish(PyObject*, PyObject* const* args, Py_ssize_t nargs) {
  if (nargs != 4) {
    PyErr_SetString(PyExc_TypeError, "publish(consts, state, q, dq)");
    return nullptr;
  }
  Buffer consts, state, q, dq;
  Py_ssize_t n = 0;
  if (!group_arrays(args[0], args[1], consts, state, n) || !q.get(args[2], "q", n, false) ||
      !dq.get(args[3], "dq", n, false))
    return nullptr;
  for (Py_ssize_t i = 0; i < n; ++i) publish(consts.data() + i * NC, state.data() + i * NF, q.data()[i], dq.data()[i]);
  Py_RETURN_NONE;
}

PyObject* py_command(PyObject*, PyObject* const* args, Py_ssize_t nargs) {
  if (nargs != 7) {
    PyErr_SetString(PyExc_TypeError, "command(consts, state, i, data, now, fd, out)");
    return nullptr;
  }
  Buffer consts, state, data, out;
  Py_ssize_t n = 0;
  if (!group_arrays(args[0], args[1], consts, state, n)) return nullptr;
  const Py_ssize_t i = PyLong_AsSsize_t(args[2]);
  if (i == -1 && PyErr_Occurred()) return nullptr;
  if (i < 0 || i >= n) {
    PyErr_Format(PyExc_ValueError, "motor index %zd not in 0..%zd", i, n - 1);
    return nullptr;
  }
  const double now = PyFloat_AsDouble(args[4]);
  if (now == -1.0 && PyErr_Occurred()) return nullptr;
  const int fd = PyObject_IsTrue(args[5]);
  if (fd < 0 || !data.bytes(args[3], false) || !out.bytes(args[6], true)) return nullptr;
  if (out.len() < (fd ? kCanfdMtu : kCanMtu)) {
    PyErr_Format(PyExc_ValueError, "out must hold %ld bytes", fd ? kCanfdMtu : kCanMtu);
    return nullptr;
  }
  const double* c = consts.data() + i * NC;
  double* s = state.data() + i * NF;
  if (!takes_command(s, data.raw(), static_cast<long>(data.len()))) return PyLong_FromLong(0);
  apply_command(c, s, data.raw(), now);
  const long size = write_reply(c, s, fd != 0, out.raw());
  return PyLong_FromLong(size | (round_complete(state.data(), static_cast<long>(n)) ? kRoundComplete : 0));
}

#define HIL_METHOD(name, fn, doc) \
  {name, reinterpret_cast<PyCFunction>(reinterpret_cast<void (*)()>(fn)), METH_FASTCALL, doc}

PyMethodDef kMethods[] = {
    HIL_METHOD("torques", py_torques, "torques(consts, state, out): joint-side torques the motors apply now"),
    HIL_METHOD("publish", py_publish, "publish(consts, state, q, dq): the arm's state as the motors read it"),
    HIL_METHOD("command", py_command,
               "command(consts, state, i, data, now, fd, out) -> int: a plain command applied and answered "
               "(frame size | 0x10000 when it completed a round), or 0: not handled here"),
    {nullptr, nullptr, 0, nullptr}};

PyModuleDef kModule = {PyModuleDef_HEAD_INIT, "_mit_native",
                       "Compiled per-frame work of the emulated MIT motors (see virtual_bus/mit_device.py).", -1,
                       kMethods};

}  // namespace

PyMODINIT_FUNC PyInit__mit_native() {
  PyObject* module = PyModule_Create(&kModule);
  if (module != nullptr && PyModule_AddIntConstant(module, "ROUND_COMPLETE", kRoundComplete) != 0) {
    Py_DECREF(module);
    return nullptr;
  }
  if (module != nullptr && (PyModule_AddIntConstant(module, "NC", NC) != 0 || PyModule_AddIntConstant(module, "NF", NF) != 0)) {
    Py_DECREF(module);
    return nullptr;
  }
  return module;
}
