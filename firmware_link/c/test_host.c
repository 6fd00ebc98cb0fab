/*
 * test_host.c - host test of the C reference (uses stdio; the library itself does not).
 *
 *   test_host vectors FILE.json   check every vector of firmware_link/test_vectors.json
 *   test_host stream [FILE|-]     decode a byte stream (e.g. frames from the Python side):
 *                                 one canonical line per good packet, then the counters
 *
 * Exit 0 when every check passed, 1 on a failed check, 2 on bad usage or an unreadable file.
 */
#include <stdio.h>
#include <stdlib.h>
#include <string.h>

#include "ranging_link.h"

#define LINE_MAX_LEN 16384
#define BIN_MAX 4096

static int append(char *out, size_t cap, size_t *len, const char *fmt, long value)
{
    int n = snprintf(out + *len, cap - *len, fmt, value);
    if (n < 0 || (size_t)n >= cap - *len) {
        return 0;
    }
    *len += (size_t)n;
    return 1;
}

/* The canonical one-line description; the same text as firmware_link.framing.describe(). */
static void describe(const rl_packet_t *p, char *out, size_t cap)
{
    size_t len = 0;
    unsigned i;
    int n = snprintf(out, cap, "type=0x%02x seq=%u t_ms=%lu payload=[", p->type, p->seq,
                     (unsigned long)p->t_ms);
    if (n < 0 || (size_t)n >= cap) {
        out[0] = '\0';
        return;
    }
    len = (size_t)n;
    switch (p->type) {
    case RL_TYPE_OBJECTS:
        for (i = 0; i < p->u.objects.count; ++i) {
            const rl_object_t *o = &p->u.objects.items[i];
            append(out, cap, &len, i ? ",[%ld" : "[%ld", (long)o->id);
            append(out, cap, &len, ",%ld", (long)o->class_id);
            append(out, cap, &len, ",%ld", (long)o->distance_mm);
            append(out, cap, &len, ",%ld", (long)o->bearing_cdeg);
            if (o->class_id == RL_CLASS_MARKER) { /* a marker's row: its id and yaw too */
                append(out, cap, &len, ",%ld", (long)o->confidence_pct);
                append(out, cap, &len, ",%ld", (long)o->marker_id);
                append(out, cap, &len, ",%ld]", (long)o->yaw_cdeg);
            } else {
                append(out, cap, &len, ",%ld]", (long)o->confidence_pct);
            }
        }
        break;
    case RL_TYPE_HEARTBEAT:
        append(out, cap, &len, "%ld", (long)p->u.heartbeat.state);
        append(out, cap, &len, ",%ld", (long)p->u.heartbeat.fps_x10);
        append(out, cap, &len, ",%ld", (long)p->u.heartbeat.health_bits);
        break;
    case RL_TYPE_SECTORS:
        append(out, cap, &len, "%ld", (long)p->u.sectors.first_bearing_cdeg);
        append(out, cap, &len, ",%ld,[", (long)p->u.sectors.step_cdeg);
        for (i = 0; i < p->u.sectors.count; ++i) {
            append(out, cap, &len, i ? ",%ld" : "%ld", (long)p->u.sectors.distance_mm[i]);
        }
        append(out, cap, &len, "]", 0);
        break;
    case RL_TYPE_PING:
    case RL_TYPE_PONG:
        append(out, cap, &len, "%ld", (long)p->u.ping.token);
        break;
    case RL_TYPE_SELECT:
        append(out, cap, &len, "%ld", (long)p->u.select.mask);
        break;
    default:
        break;
    }
    append(out, cap, &len, "]", 0);
}

/* The string value of "key": "..." on this line (no escapes in the vectors file). */
static int field(const char *line, const char *key, char *out, size_t cap)
{
    char pattern[64];
    const char *start, *end;
    snprintf(pattern, sizeof pattern, "\"%s\": \"", key);
    start = strstr(line, pattern);
    if (!start) {
        return 0;
    }
    start += strlen(pattern);
    end = strchr(start, '"');
    if (!end || (size_t)(end - start) >= cap) {
        return 0;
    }
    memcpy(out, start, (size_t)(end - start));
    out[end - start] = '\0';
    return 1;
}

static int unhex(const char *hex, uint8_t *out, size_t cap, size_t *len)
{
    size_t n = strlen(hex), i;
    if (n % 2u || n / 2u > cap) {
        return 0;
    }
    for (i = 0; i < n / 2u; ++i) {
        unsigned v;
        if (sscanf(hex + 2u * i, "%2x", &v) != 1) {
            return 0;
        }
        out[i] = (uint8_t)v;
    }
    *len = n / 2u;
    return 1;
}

static void tohex(const uint8_t *data, size_t len, char *out)
{
    size_t i;
    for (i = 0; i < len; ++i) {
        sprintf(out + 2u * i, "%02x", data[i]);
    }
    out[2u * len] = '\0';
}

static const char *changed_counter(const rl_counters_t *before, const rl_counters_t *after)
{
    if (after->bad_cobs != before->bad_cobs) return "bad_cobs";
    if (after->oversize != before->oversize) return "oversize";
    if (after->runt != before->runt) return "runt";
    if (after->bad_crc != before->bad_crc) return "bad_crc";
    if (after->bad_version != before->bad_version) return "bad_version";
    if (after->unknown_type != before->unknown_type) return "unknown_type";
    if (after->bad_payload != before->bad_payload) return "bad_payload";
    if (after->frames != before->frames) return "frames";
    return "none";
}

static rl_decoder_t decoder; /* static: ~1 KB, as on a controller */

/* Feed one frame; return the number of good packets it produced. */
static int feed(const uint8_t *data, size_t len)
{
    size_t i;
    int good = 0;
    for (i = 0; i < len; ++i) {
        good += rl_decoder_push(&decoder, data[i]);
    }
    return good;
}

static int check_vector(const char *line, int *checked)
{
    static char kind[32], name[128], hex[LINE_MAX_LEN], expect[LINE_MAX_LEN], got[LINE_MAX_LEN];
    static uint8_t bin[BIN_MAX], enc[BIN_MAX];
    size_t len = 0, n;
    if (!field(line, "kind", kind, sizeof kind)) {
        return 1; /* not a vector line */
    }
    if (!field(line, "name", name, sizeof name) || !field(line, "hex", hex, sizeof hex) ||
        !field(line, "expect", expect, sizeof expect) || !unhex(hex, bin, sizeof bin, &len)) {
        fprintf(stderr, "malformed vector line: %.80s\n", line);
        return 0;
    }
    ++*checked;
    if (strcmp(kind, "crc") == 0) {
        sprintf(got, "%04x", rl_crc16(bin, len));
    } else if (strcmp(kind, "cobs") == 0) {
        size_t back = 0;
        n = rl_cobs_encode(bin, len, enc, sizeof enc);
        tohex(enc, n, got);
        if (strcmp(got, expect) == 0 &&
            (rl_cobs_decode(enc, n, enc + n, sizeof enc - n, &back) != RL_OK || back != len ||
             memcmp(enc + n, bin, len) != 0)) {
            strcpy(got, "decode does not invert encode");
        }
    } else if (strcmp(kind, "frame") == 0) {
        if (feed(bin, len) != 1) {
            snprintf(got, sizeof got, "no packet (%s)",
                     changed_counter(&(rl_counters_t){0}, &decoder.counters));
        } else {
            describe(&decoder.packet, got, sizeof got);
            if (strcmp(got, expect) == 0 && (decoder.packet.type == RL_TYPE_PING ||
                                             decoder.packet.type == RL_TYPE_SELECT)) {
                /* the controller's encoders must produce these frames byte for byte */
                const rl_packet_t *p = &decoder.packet;
                n = p->type == RL_TYPE_PING
                        ? rl_encode_ping(p->seq, p->t_ms, p->u.ping.token, enc, sizeof enc)
                        : rl_encode_select(p->seq, p->t_ms, p->u.select.mask, enc, sizeof enc);
                if (n != len || memcmp(enc, bin, len) != 0) {
                    tohex(enc, n, got);
                    strcat(got, " (re-encoded)");
                }
            }
        }
    } else if (strcmp(kind, "bad") == 0) {
        rl_counters_t before = decoder.counters;
        int good = feed(bin, len);
        snprintf(got, sizeof got, "%s", good ? "frames" : changed_counter(&before, &decoder.counters));
    } else {
        fprintf(stderr, "unknown vector kind %s\n", kind);
        return 0;
    }
    if (strcmp(got, expect) != 0) {
        fprintf(stderr, "FAIL %s %s:\n  expected %s\n  got      %s\n", kind, name, expect, got);
        return 0;
    }
    return 1;
}

static int run_vectors(const char *path)
{
    static char line[LINE_MAX_LEN];
    int checked = 0, failed = 0;
    FILE *fp = fopen(path, "r");
    if (!fp) {
        perror(path);
        return 2;
    }
    while (fgets(line, sizeof line, fp)) {
        rl_decoder_init(&decoder);
        if (!check_vector(line, &checked)) {
            ++failed;
        }
    }
    fclose(fp);
    printf("vectors: %d checked, %d failed\n", checked, failed);
    return (failed || checked == 0) ? 1 : 0;
}

static int run_stream(const char *path)
{
    static char text[LINE_MAX_LEN];
    uint8_t buf[512];
    size_t n, i;
    FILE *fp = (strcmp(path, "-") == 0) ? stdin : fopen(path, "rb");
    if (!fp) {
        perror(path);
        return 2;
    }
    rl_decoder_init(&decoder);
    while ((n = fread(buf, 1, sizeof buf, fp)) > 0) {
        for (i = 0; i < n; ++i) {
            if (rl_decoder_push(&decoder, buf[i])) {
                describe(&decoder.packet, text, sizeof text);
                puts(text);
            }
        }
    }
    if (fp != stdin) {
        fclose(fp);
    }
    printf("counters frames=%lu bad_cobs=%lu oversize=%lu runt=%lu bad_crc=%lu bad_version=%lu "
           "unknown_type=%lu bad_payload=%lu\n",
           (unsigned long)decoder.counters.frames, (unsigned long)decoder.counters.bad_cobs,
           (unsigned long)decoder.counters.oversize, (unsigned long)decoder.counters.runt,
           (unsigned long)decoder.counters.bad_crc, (unsigned long)decoder.counters.bad_version,
           (unsigned long)decoder.counters.unknown_type,
           (unsigned long)decoder.counters.bad_payload);
    return 0;
}

int main(int argc, char **argv)
{
    if (argc == 3 && strcmp(argv[1], "vectors") == 0) {
        return run_vectors(argv[2]);
    }
    if ((argc == 2 || argc == 3) && strcmp(argv[1], "stream") == 0) {
        return run_stream(argc == 3 ? argv[2] : "-");
    }
    fprintf(stderr, "usage: %s vectors FILE.json | %s stream [FILE|-]\n", argv[0], argv[0]);
    return 2;
}
