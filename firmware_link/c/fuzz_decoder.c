/*
 * fuzz_decoder.c - fuzz harness of the C decoder.
 *
 * libFuzzer (clang):  clang -fsanitize=fuzzer,address,undefined fuzz_decoder.c ranging_link.c
 * Standalone (gcc, no libFuzzer):  add -DRL_STANDALONE_FUZZ; then
 *     fuzz_standalone SECONDS [SEED]
 * feeds random byte strings and mutations of valid frames for SECONDS seconds.
 *
 * Every input goes through the streaming decoder, the packet decoder and a COBS round trip;
 * an invariant broken aborts (the sanitizers catch reads past a buffer and UB).
 */
#include <stdint.h>
#include <stdlib.h>
#include <string.h>

#include "ranging_link.h"

#define CHECK(cond)      \
    do {                 \
        if (!(cond)) {   \
            abort();     \
        }                \
    } while (0)

static void check_packet(const rl_packet_t *p)
{
    uint8_t frame[RL_MAX_FRAME];
    size_t n = 0;
    CHECK(p->version == RL_VERSION);
    switch (p->type) {
    case RL_TYPE_OBJECTS:
        CHECK(p->u.objects.count <= RL_MAX_OBJECTS);
        break;
    case RL_TYPE_SECTORS:
        CHECK(p->u.sectors.count <= RL_MAX_SECTORS);
        CHECK(p->u.sectors.step_cdeg >= 1u);
        break;
    case RL_TYPE_PING:
        n = rl_encode_ping(p->seq, p->t_ms, p->u.ping.token, frame, sizeof frame);
        break;
    case RL_TYPE_SELECT:
        n = rl_encode_select(p->seq, p->t_ms, p->u.select.mask, frame, sizeof frame);
        break;
    case RL_TYPE_HEARTBEAT:
    case RL_TYPE_PONG:
        break;
    default:
        CHECK(0);
    }
    if (n) { /* what the controller encodes, it decodes back to the same values */
        static rl_decoder_t again;
        size_t i;
        int good = 0;
        rl_decoder_init(&again);
        for (i = 0; i < n; ++i) {
            good += rl_decoder_push(&again, frame[i]);
        }
        CHECK(good == 1);
        CHECK(again.packet.seq == p->seq && again.packet.t_ms == p->t_ms);
        CHECK(p->type == RL_TYPE_PING ? again.packet.u.ping.token == p->u.ping.token
                                      : again.packet.u.select.mask == p->u.select.mask);
    }
}

int LLVMFuzzerTestOneInput(const uint8_t *data, size_t size);

int LLVMFuzzerTestOneInput(const uint8_t *data, size_t size)
{
    static rl_decoder_t d;
    static uint8_t enc[2048], dec[2048];
    uint8_t small[8];
    rl_packet_t p;
    size_t i, n, back = 0;
    uint32_t total;

    /* 1. the byte stream, as a UART would deliver it, then a closing delimiter */
    rl_decoder_init(&d);
    for (i = 0; i < size; ++i) {
        if (rl_decoder_push(&d, data[i])) {
            check_packet(&d.packet);
        }
    }
    if (rl_decoder_push(&d, 0u)) {
        check_packet(&d.packet);
    }
    total = d.counters.frames + d.counters.bad_cobs + d.counters.oversize + d.counters.runt +
            d.counters.bad_crc + d.counters.bad_version + d.counters.unknown_type +
            d.counters.bad_payload;
    CHECK(total <= size + 1u);

    /* 2. the input as one packet */
    if (rl_decode_packet(data, size, &p) == RL_OK) {
        CHECK(size <= RL_MAX_PACKET);
        check_packet(&p);
    }

    /* 3. COBS: encode/decode round trip; decoding garbage into a tiny buffer */
    if (size <= 1024u) {
        n = rl_cobs_encode(data, size, enc, sizeof enc);
        CHECK(n >= size + 1u);
        CHECK(memchr(enc, 0, n) == NULL);
        CHECK(rl_cobs_decode(enc, n, dec, sizeof dec, &back) == RL_OK);
        CHECK(back == size && memcmp(dec, data, size) == 0);
        CHECK(rl_cobs_encode(data, size, small, sizeof small) == 0 || size < sizeof small);
    }
    (void)rl_cobs_decode(data, size, small, sizeof small, &back);
    return 0;
}

#ifdef RL_STANDALONE_FUZZ
#include <stdio.h>
#include <time.h>

static uint64_t rng_state = 0x9E3779B97F4A7C15u;

static uint32_t rnd(void) /* xorshift64* */
{
    rng_state ^= rng_state >> 12;
    rng_state ^= rng_state << 25;
    rng_state ^= rng_state >> 27;
    return (uint32_t)((rng_state * 0x2545F4914F6CDD1Du) >> 32);
}

int main(int argc, char **argv)
{
    static const uint8_t heartbeat[] = {0x93, 0x01, 0xcd, 0x01, 0x2c, 0x00};
    static const uint8_t objects[] = {0x92, 0x95, 0x03, 0x01, 0xcd, 0x03, 0x52, 0xd1, 0xfb,
                                      0x1e, 0x5c, 0x95, 0x01, 0x02, 0xcd, 0x09, 0x60, 0xcd,
                                      0x0b, 0xb8, 0x4b};
    static const uint8_t sectors[] = {0x93, 0xd1, 0xf4, 0x48, 0xcd, 0x01, 0x90, 0x93,
                                      0x00, 0xcd, 0x04, 0xb0, 0xcd, 0xff, 0xff};
    static const uint8_t pong[] = {0x91, 0xce, 0xde, 0xad, 0xbe, 0xef};
    static uint8_t seeds[8][RL_MAX_FRAME];
    static size_t seed_len[8];
    static uint8_t input[4096];
    double seconds = argc > 1 ? atof(argv[1]) : 5.0;
    unsigned long iterations = 0;
    clock_t start = clock();
    size_t n_seeds = 0, len, k;

    if (argc > 2) {
        rng_state = strtoull(argv[2], NULL, 10) | 1u;
    }
    seed_len[n_seeds] = rl_encode_frame(RL_TYPE_HEARTBEAT, 1, 1000, heartbeat, sizeof heartbeat,
                                        seeds[n_seeds], RL_MAX_FRAME); ++n_seeds;
    seed_len[n_seeds] = rl_encode_frame(RL_TYPE_OBJECTS, 2, 1033, objects, sizeof objects,
                                        seeds[n_seeds], RL_MAX_FRAME); ++n_seeds;
    seed_len[n_seeds] = rl_encode_frame(RL_TYPE_SECTORS, 3, 1066, sectors, sizeof sectors,
                                        seeds[n_seeds], RL_MAX_FRAME); ++n_seeds;
    seed_len[n_seeds] = rl_encode_frame(RL_TYPE_PONG, 4, 1100, pong, sizeof pong,
                                        seeds[n_seeds], RL_MAX_FRAME); ++n_seeds;
    seed_len[n_seeds] = rl_encode_ping(5, 1200, 77, seeds[n_seeds], RL_MAX_FRAME); ++n_seeds;
    seed_len[n_seeds] = rl_encode_select(6, 1300, 3, seeds[n_seeds], RL_MAX_FRAME); ++n_seeds;
    for (k = 0; k < n_seeds; ++k) {
        CHECK(seed_len[k] > 0u);
    }

    while ((double)(clock() - start) / CLOCKS_PER_SEC < seconds) {
        uint32_t mode = rnd() % 4u;
        len = 0;
        if (mode == 0u) { /* random bytes, random length */
            len = rnd() % 700u;
            for (k = 0; k < len; ++k) {
                input[k] = (uint8_t)rnd();
            }
        } else { /* valid frames, concatenated, then mutated */
            uint32_t frames = 1u + rnd() % 4u, f, flips;
            for (f = 0; f < frames; ++f) {
                size_t s = rnd() % n_seeds;
                memcpy(input + len, seeds[s], seed_len[s]);
                len += seed_len[s];
            }
            flips = mode == 1u ? 0u : 1u + rnd() % 6u;
            for (f = 0; f < flips; ++f) {
                uint32_t what = rnd() % 4u;
                size_t at = rnd() % len;
                if (what == 0u) {
                    input[at] ^= (uint8_t)(1u << (rnd() % 8u)); /* bit flip */
                } else if (what == 1u) {
                    input[at] = (uint8_t)rnd(); /* byte replaced */
                } else if (what == 2u) {
                    len = at + 1u; /* truncation */
                } else if (len + 300u < sizeof input) { /* a run inserted (oversize) */
                    size_t run = rnd() % 300u;
                    memmove(input + at + run, input + at, len - at);
                    memset(input + at, (int)(1u + rnd() % 255u), run);
                    len += run;
                }
            }
        }
        LLVMFuzzerTestOneInput(input, len);
        ++iterations;
    }
    printf("fuzz_standalone: %lu inputs in %.1f s, no crash\n", iterations, seconds);
    return 0;
}
#endif
