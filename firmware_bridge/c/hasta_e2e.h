/* End-to-end check of the HASTA robot bus (firmware_bridge/hasta.dbc), for the boards'
 * firmware next to the cantools-generated hasta.h/hasta.c.
 *
 * Byte 0 of every message is CRC-8/SAE-J1850 (poly 0x1D, init 0xFF, xorout 0xFF, not
 * reflected) over the frame id as two little-endian bytes followed by payload bytes 1..n-1.
 * Pack the message with crc = 0, then store hasta_e2e_crc(frame_id, data, length) in data[0].
 * On receive, compare data[0] with hasta_e2e_crc(...) before unpacking.
 */
#ifndef HASTA_E2E_H
#define HASTA_E2E_H

#include <stddef.h>
#include <stdint.h>

static inline uint8_t hasta_crc8_update(uint8_t crc, uint8_t byte)
{
    int bit;
    crc ^= byte;
    for (bit = 0; bit < 8; bit++) {
        unsigned int shifted = ((unsigned int)crc << 1) & 0xFFu;
        crc = (uint8_t)((crc & 0x80u) ? (shifted ^ 0x1Du) : shifted);
    }
    return crc;
}

static inline uint8_t hasta_e2e_crc(uint32_t frame_id, const uint8_t *data, size_t length)
{
    size_t i;
    uint8_t crc = 0xFFu;
    crc = hasta_crc8_update(crc, (uint8_t)(frame_id & 0xFFu));
    crc = hasta_crc8_update(crc, (uint8_t)((frame_id >> 8) & 0xFFu));
    for (i = 1; i < length; i++) {
        crc = hasta_crc8_update(crc, data[i]);
    }
    return (uint8_t)(crc ^ 0xFFu);
}

#endif /* HASTA_E2E_H */
