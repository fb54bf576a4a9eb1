// The compiled CiA 402 loop's layouts and PDO packing (_cia402_server.hpp; Python side:
// virtual_bus/cia402_server.py, which reads the offsets from the module's CIA_* constants): the
// per-drive constants and state it shares with Python as float64 rows, and a PDO's fields packed
// and applied as cia402_pdo.compile_fast's struct does.
#pragma once

#include <cmath>
#include <cstdint>

namespace cia {

// per drive constants
enum Const { NODE_ID, COUNTS_PER_RAD, RATED_NM, GEAR, MAX_TORQUE, STATUSWORD, MODE_DISPLAY, ERROR_CODE,
             ERROR_REGISTER, SYNC_OVERFLOW, RPDO0, SLOTS = 4 };
// a PDO's slot in the constants (number k + 1 at RPDO0 + k·SLOT, TPDO0 + k·SLOT)
enum Slot { P_COB, P_ENABLED, P_TRANS, P_NBYTES, P_SYNC_START, P_NFIELDS, P_FIELD0, SLOT = P_FIELD0 + 8 };
constexpr long TPDO0 = RPDO0 + SLOTS * SLOT, NC = TPDO0 + SLOTS * SLOT;
// a field: kind + 16 · size in bytes + 256 · signed
enum Field { F_STATUSWORD, F_POSITION, F_VELOCITY, F_TORQUE, F_CONTROLWORD, F_TARGET, F_MODE, F_ERROR_CODE,
             F_ERROR_REGISTER };
// per drive state, read and written in place
enum State { CONTROLWORD, PREVIOUS_CONTROLWORD, TARGET, APPLIED, POSITION, VELOCITY, SYNC_COUNT,
             STARTED0, RPDO_TIME0 = STARTED0 + SLOTS, LATCH_ORDER0 = RPDO_TIME0 + SLOTS,
             LATCH_LEN0 = LATCH_ORDER0 + SLOTS, LATCH_DATA0 = LATCH_LEN0 + SLOTS, NF = LATCH_DATA0 + SLOTS };
enum Io { IO_T0, IO_RETURN_BY, IO_DRIVES_DUE, IO_STOP_AT_T, IO_SEQ, IO_PLANT_T, IO_DROPS, IO_FRAMES,
          IO_FRAMES_TX, IO_TX_ERRORS, IO_TRIGGERS, IO_LAST_RX, IO_LENGTH, IO_TRACED, IO_CYCLE_START, IO_SIZE };

constexpr std::uint32_t kSync = 0x80;
constexpr long kFrame = 16, kStamped = 24;

inline long long wrap_int32(long long value) { return static_cast<std::int32_t>(static_cast<std::uint32_t>(value)); }

// JointScaling.rad_to_counts (Python's round: half to even, as nearbyint) wrapped like an int32
inline double counts(double x, double counts_per_rad) {
  return static_cast<double>(wrap_int32(static_cast<long long>(std::nearbyint(x * counts_per_rad))));
}

inline double field_value(const double* c, const double* s, int kind) {
  switch (kind) {
    case F_STATUSWORD: return c[STATUSWORD];
    case F_POSITION: return s[POSITION];
    case F_VELOCITY: return s[VELOCITY];
    case F_TORQUE: return s[APPLIED];
    case F_CONTROLWORD: return s[CONTROLWORD];
    case F_TARGET: return s[TARGET];
    case F_MODE: return c[MODE_DISPLAY];
    case F_ERROR_CODE: return c[ERROR_CODE];
    default: return c[ERROR_REGISTER];
  }
}

// A TPDO packed as compile_fast's struct.pack packs it (little endian, each field its size).
inline long pack_tpdo(const double* c, const double* s, const double* pdo, std::uint8_t* out) {
  long offset = 0;
  for (long f = 0; f < static_cast<long>(pdo[P_NFIELDS]); ++f) {
    const int code = static_cast<int>(pdo[P_FIELD0 + f]);
    const int size = (code >> 4) & 0xF;
    const auto value = static_cast<std::uint64_t>(static_cast<long long>(field_value(c, s, code & 0xF)));
    for (int b = 0; b < size; ++b) out[offset + b] = static_cast<std::uint8_t>(value >> (8 * b));
    offset += size;
  }
  return offset;
}

// An RPDO applied as compile_fast's struct.unpack_from and setattr apply it: controlword and target.
inline void apply_rpdo(double* s, const double* pdo, const std::uint8_t* data) {
  long offset = 0;
  for (long f = 0; f < static_cast<long>(pdo[P_NFIELDS]); ++f) {
    const int code = static_cast<int>(pdo[P_FIELD0 + f]);
    const int size = (code >> 4) & 0xF;
    std::uint64_t raw = 0;
    for (int b = 0; b < size; ++b) raw |= static_cast<std::uint64_t>(data[offset + b]) << (8 * b);
    long long value = static_cast<long long>(raw);
    if ((code & 0x100) && size < 8 && (raw >> (8 * size - 1)) & 1u) value -= 1LL << (8 * size);
    s[(code & 0xF) == F_CONTROLWORD ? CONTROLWORD : TARGET] = static_cast<double>(value);
    offset += size;
  }
}

}  // namespace cia
