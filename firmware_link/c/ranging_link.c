/*
 * ranging_link.c - C99 reference encoder/decoder of the ranging service's serial link.
 * See ranging_link.h and firmware_link/PROTOCOL.md.  No allocation, no libc calls.
 */
#include "ranging_link.h"

/* ------------------------------------------------------------------------- CRC */

uint16_t rl_crc16_update(uint16_t crc, const uint8_t *data, size_t len)
{
    size_t i;
    int bit;
    for (i = 0; i < len; ++i) {
        crc = (uint16_t)(crc ^ ((uint16_t)data[i] << 8));
        for (bit = 0; bit < 8; ++bit) {
            if (crc & 0x8000u) {
                crc = (uint16_t)((crc << 1) ^ 0x1021u);
            } else {
                crc = (uint16_t)(crc << 1);
            }
        }
    }
    return crc;
}

uint16_t rl_crc16(const uint8_t *data, size_t len)
{
    return rl_crc16_update(0xFFFFu, data, len);
}

/* ------------------------------------------------------------------------- COBS */

size_t rl_cobs_encode(const uint8_t *src, size_t len, uint8_t *dst, size_t dst_cap)
{
    size_t out = 1;      /* next free byte in dst */
    size_t code_at = 0;  /* where the current block's code byte goes */
    uint8_t code = 1;
    int ended_on_full_block = 0;
    size_t i;

    if (dst_cap < 1u) {
        return 0;
    }
    for (i = 0; i < len; ++i) {
        ended_on_full_block = 0;
        if (src[i] == 0u) {
            dst[code_at] = code;
            code = 1;
            if (out >= dst_cap) {
                return 0;
            }
            code_at = out++;
        } else {
            if (out >= dst_cap) {
                return 0;
            }
            dst[out++] = src[i];
            ++code;
            if (code == 0xFFu) { /* 254 data bytes: block without an implied zero */
                dst[code_at] = code;
                code = 1;
                ended_on_full_block = 1;
                if (i + 1u < len) {
                    if (out >= dst_cap) {
                        return 0;
                    }
                    code_at = out++;
                }
            }
        }
    }
    if (!ended_on_full_block) {
        dst[code_at] = code;
    }
    return out;
}

rl_status_t rl_cobs_decode(const uint8_t *src, size_t len, uint8_t *dst, size_t dst_cap,
                           size_t *out_len)
{
    size_t i = 0, out = 0, k;
    while (i < len) {
        uint8_t code = src[i];
        size_t end;
        if (code == 0u) {
            return RL_ERR_BAD_COBS;
        }
        end = i + code;
        if (end > len) {
            return RL_ERR_BAD_COBS;
        }
        for (k = i + 1u; k < end; ++k) {
            if (src[k] == 0u) {
                return RL_ERR_BAD_COBS;
            }
            if (out >= dst_cap) {
                return RL_ERR_BUFFER;
            }
            dst[out++] = src[k];
        }
        i = end;
        if (code != 0xFFu && i < len) {
            if (out >= dst_cap) {
                return RL_ERR_BUFFER;
            }
            dst[out++] = 0u;
        }
    }
    *out_len = out;
    return RL_OK;
}

/* ------------------------------------------------------------------------- msgpack reader */

typedef struct {
    const uint8_t *p;
    const uint8_t *end;
} rl_reader_t;

static int rd_u8(rl_reader_t *r, uint8_t *v)
{
    if (r->p >= r->end) {
        return 0;
    }
    *v = *r->p++;
    return 1;
}

static int rd_be(rl_reader_t *r, size_t n, uint64_t *v)
{
    size_t i;
    if ((size_t)(r->end - r->p) < n) {
        return 0;
    }
    *v = 0;
    for (i = 0; i < n; ++i) {
        *v = (*v << 8) | r->p[i];
    }
    r->p += n;
    return 1;
}

/* An array header: fixarray, array 16 or array 32. */
static int rd_array(rl_reader_t *r, uint32_t *n)
{
    uint8_t tag;
    uint64_t v;
    if (!rd_u8(r, &tag)) {
        return 0;
    }
    if ((tag & 0xF0u) == 0x90u) {
        *n = tag & 0x0Fu;
        return 1;
    }
    if (tag == 0xDCu && rd_be(r, 2, &v)) {
        *n = (uint32_t)v;
        return 1;
    }
    if (tag == 0xDDu && rd_be(r, 4, &v)) {
        *n = (uint32_t)v;
        return 1;
    }
    return 0;
}

/* Any msgpack integer (fixints, uint 8..64, int 8..64), checked against [lo, hi]. */
static int rd_int(rl_reader_t *r, int64_t lo, int64_t hi, int64_t *out)
{
    uint8_t tag;
    uint64_t v;
    int64_t s;
    if (!rd_u8(r, &tag)) {
        return 0;
    }
    if (tag <= 0x7Fu) {
        s = tag;
    } else if (tag >= 0xE0u) {
        s = (int64_t)tag - 256;
    } else if (tag >= 0xCCu && tag <= 0xCFu) { /* uint 8/16/32/64 */
        if (!rd_be(r, (size_t)1u << (tag - 0xCCu), &v) || v > (uint64_t)INT64_MAX) {
            return 0;
        }
        s = (int64_t)v;
    } else if (tag >= 0xD0u && tag <= 0xD3u) { /* int 8/16/32/64, two's complement */
        size_t n = (size_t)1u << (tag - 0xD0u);
        if (!rd_be(r, n, &v)) {
            return 0;
        }
        if (n < 8u && (v & ((uint64_t)1u << (8u * n - 1u)))) {
            s = (int64_t)v - (int64_t)((uint64_t)1u << (8u * n)); /* v < 2^32: no overflow */
        } else if (n == 8u && v > (uint64_t)INT64_MAX) {
            s = -(int64_t)(~v) - 1; /* ~v <= INT64_MAX here */
        } else {
            s = (int64_t)v;
        }
    } else {
        return 0;
    }
    if (s < lo || s > hi) {
        return 0;
    }
    *out = s;
    return 1;
}

static int decode_payload(uint8_t type, rl_reader_t *r, rl_packet_t *out)
{
    uint32_t n, i;
    int64_t v[7];
    switch (type) {
    case RL_TYPE_OBJECTS:
        if (!rd_array(r, &n) || n > RL_MAX_OBJECTS) {
            return 0;
        }
        for (i = 0; i < n; ++i) {
            uint32_t fields;
            rl_object_t *o = &out->u.objects.items[i];
            /* 5 fields; a marker's row (class RL_CLASS_MARKER) 7: its marker id and yaw */
            if (!rd_array(r, &fields) || (fields != 5u && fields != 7u) || !rd_int(r, 0, 0xFFFF, &v[0]) ||
                !rd_int(r, 0, 0xFF, &v[1]) || (fields == 7u) != (v[1] == RL_CLASS_MARKER) ||
                !rd_int(r, 0, 0xFFFF, &v[2]) || !rd_int(r, -18000, 18000, &v[3]) ||
                !rd_int(r, 0, 100, &v[4])) {
                return 0;
            }
            v[5] = 0;
            v[6] = 0;
            if (fields == 7u && (!rd_int(r, 0, 0xFFFF, &v[5]) || !rd_int(r, -18000, 18000, &v[6]))) {
                return 0;
            }
            o->id = (uint16_t)v[0];
            o->class_id = (uint8_t)v[1];
            o->distance_mm = (uint16_t)v[2];
            o->bearing_cdeg = (int16_t)v[3];
            o->confidence_pct = (uint8_t)v[4];
            o->marker_id = (uint16_t)v[5];
            o->yaw_cdeg = (int16_t)v[6];
        }
        out->u.objects.count = (uint8_t)n;
        return 1;
    case RL_TYPE_HEARTBEAT:
        if (!rd_array(r, &n) || n != 3u || !rd_int(r, 0, 0xFF, &v[0]) ||
            !rd_int(r, 0, 0xFFFF, &v[1]) || !rd_int(r, 0, 0xFFFF, &v[2])) {
            return 0;
        }
        out->u.heartbeat.state = (uint8_t)v[0];
        out->u.heartbeat.fps_x10 = (uint16_t)v[1];
        out->u.heartbeat.health_bits = (uint16_t)v[2];
        return 1;
    case RL_TYPE_SECTORS:
        if (!rd_array(r, &n) || n != 3u || !rd_int(r, -18000, 18000, &v[0]) ||
            !rd_int(r, 1, 36000, &v[1]) || !rd_array(r, &n) || n > RL_MAX_SECTORS) {
            return 0;
        }
        out->u.sectors.first_bearing_cdeg = (int16_t)v[0];
        out->u.sectors.step_cdeg = (uint16_t)v[1];
        for (i = 0; i < n; ++i) {
            if (!rd_int(r, 0, 0xFFFF, &v[2])) {
                return 0;
            }
            out->u.sectors.distance_mm[i] = (uint16_t)v[2];
        }
        out->u.sectors.count = (uint16_t)n;
        return 1;
    case RL_TYPE_PING:
    case RL_TYPE_PONG:
        if (!rd_array(r, &n) || n != 1u || !rd_int(r, 0, 0xFFFFFFFF, &v[0])) {
            return 0;
        }
        out->u.ping.token = (uint32_t)v[0];
        return 1;
    case RL_TYPE_SELECT:
        if (!rd_array(r, &n) || n != 1u || !rd_int(r, 0, 0xFF, &v[0])) {
            return 0;
        }
        out->u.select.mask = (uint8_t)v[0];
        return 1;
    default:
        return 0;
    }
}

/* ------------------------------------------------------------------------- packets */

static uint16_t le16(const uint8_t *p)
{
    return (uint16_t)(p[0] | (p[1] << 8));
}

rl_status_t rl_decode_packet(const uint8_t *packet, size_t len, rl_packet_t *out)
{
    rl_reader_t r;
    uint8_t type;
    if (len > RL_MAX_PACKET) {
        return RL_ERR_OVERSIZE;
    }
    if (len < RL_HEADER_LEN + RL_CRC_LEN) {
        return RL_ERR_RUNT;
    }
    if (rl_crc16(packet, len - RL_CRC_LEN) != le16(packet + len - RL_CRC_LEN)) {
        return RL_ERR_BAD_CRC;
    }
    if (packet[0] != RL_VERSION) {
        return RL_ERR_BAD_VERSION;
    }
    type = packet[1];
    if (type != RL_TYPE_OBJECTS && type != RL_TYPE_HEARTBEAT && type != RL_TYPE_SECTORS &&
        type != RL_TYPE_PING && type != RL_TYPE_PONG && type != RL_TYPE_SELECT) {
        return RL_ERR_UNKNOWN_TYPE;
    }
    out->version = packet[0];
    out->type = type;
    out->seq = le16(packet + 2);
    out->t_ms = (uint32_t)packet[4] | ((uint32_t)packet[5] << 8) | ((uint32_t)packet[6] << 16) |
                ((uint32_t)packet[7] << 24);
    r.p = packet + RL_HEADER_LEN;
    r.end = packet + len - RL_CRC_LEN;
    if (!decode_payload(type, &r, out) || r.p != r.end) { /* trailing bytes are an error */
        return RL_ERR_BAD_PAYLOAD;
    }
    return RL_OK;
}

void rl_decoder_init(rl_decoder_t *d)
{
    uint8_t *p = (uint8_t *)d;
    size_t i;
    for (i = 0; i < sizeof *d; ++i) {
        p[i] = 0u;
    }
}

static void count(rl_counters_t *c, rl_status_t status)
{
    switch (status) {
    case RL_OK: ++c->frames; break;
    case RL_ERR_BAD_COBS: ++c->bad_cobs; break;
    case RL_ERR_OVERSIZE: ++c->oversize; break;
    case RL_ERR_RUNT: ++c->runt; break;
    case RL_ERR_BAD_CRC: ++c->bad_crc; break;
    case RL_ERR_BAD_VERSION: ++c->bad_version; break;
    case RL_ERR_UNKNOWN_TYPE: ++c->unknown_type; break;
    case RL_ERR_BAD_PAYLOAD: ++c->bad_payload; break;
    case RL_ERR_BUFFER: ++c->oversize; break; /* a body decoding to > RL_MAX_ENCODED bytes */
    }
}

int rl_decoder_push(rl_decoder_t *d, uint8_t byte)
{
    size_t n = 0;
    rl_status_t status;
    if (byte != 0u) {
        if (d->overflow) {
            return 0;
        }
        if (d->len >= RL_MAX_ENCODED) {
            d->overflow = 1;
            d->len = 0;
            return 0;
        }
        d->body[d->len++] = byte;
        return 0;
    }
    if (d->overflow) {
        d->overflow = 0;
        ++d->counters.oversize;
        return 0;
    }
    if (d->len == 0u) {
        return 0; /* empty frame: a resynchronising 0x00 */
    }
    status = rl_cobs_decode(d->body, d->len, d->scratch, sizeof d->scratch, &n);
    d->len = 0;
    if (status == RL_OK) {
        status = rl_decode_packet(d->scratch, n, &d->packet);
    }
    count(&d->counters, status);
    return status == RL_OK;
}

/* ------------------------------------------------------------------------- encoders */

/* Minimal-size msgpack unsigned integer, as the service's msgpack writer emits. */
static size_t put_uint(uint8_t *p, uint32_t v)
{
    if (v <= 0x7Fu) {
        p[0] = (uint8_t)v;
        return 1;
    }
    if (v <= 0xFFu) {
        p[0] = 0xCCu;
        p[1] = (uint8_t)v;
        return 2;
    }
    if (v <= 0xFFFFu) {
        p[0] = 0xCDu;
        p[1] = (uint8_t)(v >> 8);
        p[2] = (uint8_t)v;
        return 3;
    }
    p[0] = 0xCEu;
    p[1] = (uint8_t)(v >> 24);
    p[2] = (uint8_t)(v >> 16);
    p[3] = (uint8_t)(v >> 8);
    p[4] = (uint8_t)v;
    return 5;
}

size_t rl_encode_frame(uint8_t type, uint16_t seq, uint32_t t_ms, const uint8_t *payload,
                       size_t payload_len, uint8_t *frame, size_t cap)
{
    uint8_t packet[RL_MAX_PACKET];
    size_t len = 0, i, encoded;
    uint16_t crc;
    if (payload_len > RL_MAX_PAYLOAD) {
        return 0;
    }
    packet[len++] = (uint8_t)RL_VERSION;
    packet[len++] = type;
    packet[len++] = (uint8_t)seq;
    packet[len++] = (uint8_t)(seq >> 8);
    packet[len++] = (uint8_t)t_ms;
    packet[len++] = (uint8_t)(t_ms >> 8);
    packet[len++] = (uint8_t)(t_ms >> 16);
    packet[len++] = (uint8_t)(t_ms >> 24);
    for (i = 0; i < payload_len; ++i) {
        packet[len++] = payload[i];
    }
    crc = rl_crc16(packet, len);
    packet[len++] = (uint8_t)crc;
    packet[len++] = (uint8_t)(crc >> 8);
    encoded = rl_cobs_encode(packet, len, frame, cap);
    if (encoded == 0u || encoded >= cap) {
        return 0;
    }
    frame[encoded] = 0u;
    return encoded + 1u;
}

size_t rl_encode_ping(uint16_t seq, uint32_t t_ms, uint32_t token, uint8_t *frame, size_t cap)
{
    uint8_t payload[6];
    payload[0] = 0x91u; /* fixarray of 1 */
    return rl_encode_frame((uint8_t)RL_TYPE_PING, seq, t_ms, payload,
                           1u + put_uint(payload + 1, token), frame, cap);
}

size_t rl_encode_select(uint16_t seq, uint32_t t_ms, uint8_t mask, uint8_t *frame, size_t cap)
{
    uint8_t payload[3];
    payload[0] = 0x91u;
    return rl_encode_frame((uint8_t)RL_TYPE_SELECT, seq, t_ms, payload,
                           1u + put_uint(payload + 1, mask), frame, cap);
}
