// CRC-32C (Castagnoli, reflected polynomial 0x82F63B78), as used by iSCSI,
// ext4 and leveldb; the snapshot file's checksum. Crc32c("123456789") is
// 0xE3069283.
#pragma once

#include <cstddef>
#include <cstdint>

namespace robocse {

// The CRC-32C of data[0..n), continuing from `crc` (0 to start).
uint32_t Crc32c(const void* data, size_t n, uint32_t crc = 0);

}  // namespace robocse
