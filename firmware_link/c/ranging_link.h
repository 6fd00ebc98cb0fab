/*
 * ranging_link.h - C99 reference encoder/decoder of the ranging service's serial link.
 *
 * The wire format is documented in firmware_link/PROTOCOL.md:
 *   frame  = COBS(packet) 0x00
 *   packet = version(u8 = 1) type(u8) seq(u16 LE) t_ms(u32 LE) msgpack-payload crc(u16 LE)
 *   crc    = CRC-16/CCITT-FALSE (poly 0x1021, init 0xFFFF, MSB first, no final XOR)
 *            of every packet byte before it; a packet is at most 254 bytes.
 *
 * No dynamic allocation, no libc beyond <stdint.h>/<stddef.h>/<string.h>.  The decoder is a
 * byte-at-a-time state machine (rl_decoder_push) suited to a UART receive interrupt or a
 * DMA ring-buffer drain; one rl_decoder_t is about 1 KB.
 */
#ifndef RANGING_LINK_H
#define RANGING_LINK_H

#include <stddef.h>
#include <stdint.h>

#ifdef __cplusplus
extern "C" {
#endif

#define RL_VERSION 1u
#define RL_HEADER_LEN 8u
#define RL_CRC_LEN 2u
#define RL_MAX_PACKET 254u                                    /* bytes before COBS */
#define RL_MAX_PAYLOAD (RL_MAX_PACKET - RL_HEADER_LEN - RL_CRC_LEN) /* 244 */
#define RL_MAX_ENCODED 256u /* longest COBS body accepted between two 0x00 */
#define RL_MAX_FRAME (RL_MAX_PACKET + 2u) /* COBS overhead 1 byte + the 0x00 delimiter */
#define RL_MAX_OBJECTS 40u  /* the most a 244-byte payload can hold (6 bytes each) */
#define RL_MAX_SECTORS 240u /* likewise (1 byte each) */

/* Packet types. */
#define RL_TYPE_OBJECTS 0x01u   /* service -> controller */
#define RL_TYPE_HEARTBEAT 0x02u /* service -> controller, 1 Hz */
#define RL_TYPE_SECTORS 0x03u   /* service -> controller */
#define RL_TYPE_PING 0x81u      /* controller -> service */
#define RL_TYPE_PONG 0x82u      /* service -> controller, answers a ping */
#define RL_TYPE_SELECT 0x83u    /* controller -> service */

/* Heartbeat state codes. */
#define RL_STATE_STARTING 0u
#define RL_STATE_OK 1u
#define RL_STATE_DEGRADED 2u
#define RL_STATE_FAILED 3u
#define RL_STATE_STOPPING 4u

/* Heartbeat health bits. */
#define RL_HEALTH_LEFT_CAMERA (1u << 0)
#define RL_HEALTH_RIGHT_CAMERA (1u << 1)
#define RL_HEALTH_SKEW (1u << 2)
#define RL_HEALTH_NO_CALIBRATION (1u << 3)
#define RL_HEALTH_NO_TABLE (1u << 4)
#define RL_HEALTH_OVERLOAD (1u << 5)
#define RL_HEALTH_ZENOH (1u << 6)
#define RL_HEALTH_SERIAL_DROPS (1u << 7)
#define RL_HEALTH_SIMULATED (1u << 8)

/* Select mask bits. */
#define RL_SELECT_OBJECTS 0x01u
#define RL_SELECT_SECTORS 0x02u

typedef enum {
    RL_OK = 0,
    RL_ERR_BAD_COBS,     /* code byte past the end, or a zero inside the body */
    RL_ERR_OVERSIZE,     /* body > RL_MAX_ENCODED or packet > RL_MAX_PACKET */
    RL_ERR_RUNT,         /* packet < header + CRC */
    RL_ERR_BAD_CRC,
    RL_ERR_BAD_VERSION,  /* CRC good, version != 1 */
    RL_ERR_UNKNOWN_TYPE, /* CRC good, type not one of the six */
    RL_ERR_BAD_PAYLOAD,  /* CRC good, payload not the type's msgpack shape */
    RL_ERR_BUFFER        /* caller's output buffer too small (encoders) */
} rl_status_t;

/* class_id of a fiducial marker: its row carries marker_id and yaw_cdeg too */
#define RL_CLASS_MARKER 254u

typedef struct {
    uint16_t id;
    uint8_t class_id;
    uint16_t distance_mm; /* 1 = too close (nearer than the minimum range) */
    int16_t bearing_cdeg; /* 0.01 degree, [-18000, 18000] */
    uint8_t confidence_pct;
    uint16_t marker_id;   /* class RL_CLASS_MARKER: the marker's id in its dictionary; else 0 */
    int16_t yaw_cdeg;     /* class RL_CLASS_MARKER: its face's turn, 0.01 degree; else 0 */
} rl_object_t;

typedef struct {
    uint8_t version;
    uint8_t type;
    uint16_t seq;
    uint32_t t_ms;
    union {
        struct {
            uint8_t count;
            rl_object_t items[RL_MAX_OBJECTS]; /* nearest first */
        } objects;
        struct {
            uint8_t state;
            uint16_t fps_x10;
            uint16_t health_bits;
        } heartbeat;
        struct {
            int16_t first_bearing_cdeg; /* centre of sector 0 */
            uint16_t step_cdeg;
            uint16_t count;
            uint16_t distance_mm[RL_MAX_SECTORS]; /* 0 = unknown, 1 = too close (nearer than the minimum range) */
        } sectors;
        struct {
            uint32_t token;
        } ping; /* ping and pong */
        struct {
            uint8_t mask;
        } select;
    } u;
} rl_packet_t;

typedef struct {
    uint32_t frames, bad_cobs, oversize, runt, bad_crc, bad_version, unknown_type, bad_payload;
} rl_counters_t;

typedef struct {
    uint8_t body[RL_MAX_ENCODED]; /* COBS bytes of the frame being received */
    uint16_t len;
    uint8_t overflow;
    uint8_t scratch[RL_MAX_ENCODED]; /* decoded packet */
    rl_packet_t packet;              /* valid after rl_decoder_push returned 1 */
    rl_counters_t counters;
} rl_decoder_t;

/* CRC-16/CCITT-FALSE; rl_crc16_update continues from a previous value (start 0xFFFF). */
uint16_t rl_crc16_update(uint16_t crc, const uint8_t *data, size_t len);
uint16_t rl_crc16(const uint8_t *data, size_t len);

/* COBS.  encode: returns the encoded length (no delimiter), 0 if dst_cap is too small.
 * decode: RL_OK with *out_len, RL_ERR_BAD_COBS, or RL_ERR_BUFFER. */
size_t rl_cobs_encode(const uint8_t *src, size_t len, uint8_t *dst, size_t dst_cap);
rl_status_t rl_cobs_decode(const uint8_t *src, size_t len, uint8_t *dst, size_t dst_cap,
                           size_t *out_len);

/* Check and decode one packet (after COBS) into *out.  Error codes are checked in the order
 * oversize, runt, crc, version, type, payload. */
rl_status_t rl_decode_packet(const uint8_t *packet, size_t len, rl_packet_t *out);

void rl_decoder_init(rl_decoder_t *d);
/* Push one received byte.  Returns 1 when it completed a good packet (in d->packet),
 * else 0; bad frames are counted in d->counters and dropped.  Empty frames are ignored. */
int rl_decoder_push(rl_decoder_t *d, uint8_t byte);

/* Encoders: write a whole frame (COBS + 0x00) into frame[cap]; return its length or 0.
 * rl_encode_frame takes a ready msgpack payload; the others build theirs. */
size_t rl_encode_frame(uint8_t type, uint16_t seq, uint32_t t_ms, const uint8_t *payload,
                       size_t payload_len, uint8_t *frame, size_t cap);
size_t rl_encode_ping(uint16_t seq, uint32_t t_ms, uint32_t token, uint8_t *frame, size_t cap);
size_t rl_encode_select(uint16_t seq, uint32_t t_ms, uint8_t mask, uint8_t *frame, size_t cap);

#ifdef __cplusplus
}
#endif
#endif /* RANGING_LINK_H */
