/*
 * Host unit tests of armctl_protocol.c: the shared vectors (protocol/vectors.txt, also read by
 * tests/test_wire.py) and the device behaviour (arming, clamping, e-stop, watchdog, CONFIGURE,
 * periodic STATE, lost bytes). Usage: test_protocol path/to/vectors.txt
 */
#include "test_util.h"

#define MAX_TOKENS 24
#define LINE_MAX_LEN 512

static const struct {
    const char *name;
    uint8_t type;
} TYPES[] = {
    {"PING", ARMCTL_PING},   {"HELLO_REQ", ARMCTL_HELLO_REQ}, {"SET_TARGETS", ARMCTL_SET_TARGETS},
    {"ESTOP", ARMCTL_ESTOP}, {"RESET", ARMCTL_RESET},         {"CONFIGURE", ARMCTL_CONFIGURE},
    {"PONG", ARMCTL_PONG},   {"HELLO", ARMCTL_HELLO},         {"STATE", ARMCTL_STATE},
    {"ERROR", ARMCTL_ERROR}, {"CLOCK_REQ", ARMCTL_CLOCK_REQ}, {"QUEUE_TARGETS", ARMCTL_QUEUE_TARGETS},
    {"CLOCK", ARMCTL_CLOCK},
};

static int type_from_name(const char *name)
{
    for (size_t i = 0; i < sizeof TYPES / sizeof TYPES[0]; i++) {
        if (strcmp(TYPES[i].name, name) == 0) {
            return TYPES[i].type;
        }
    }
    return -1;
}

typedef struct {
    char *tok[MAX_TOKENS];
    int n;
} fields_t;

static const char *optional_field(const fields_t *f, const char *name)
{
    size_t len = strlen(name);
    for (int i = 0; i < f->n; i++) {
        if (strncmp(f->tok[i], name, len) == 0 && f->tok[i][len] == '=') {
            return f->tok[i] + len + 1;
        }
    }
    return NULL;
}

static const char *field(const fields_t *f, const char *name)
{
    const char *value = optional_field(f, name);
    if (value == NULL) {
        fprintf(stderr, "vector lacks field %s\n", name);
        exit(2);
    }
    return value;
}

static uint8_t *put16(uint8_t *p, unsigned long v)
{
    p[0] = (uint8_t)v;
    p[1] = (uint8_t)(v >> 8);
    return p + 2;
}

static uint8_t *put32(uint8_t *p, unsigned long v)
{
    return put16(put16(p, v & 0xFFFF), v >> 16);
}

/* Parse "a,b,c,d" into ARMCTL_JOINTS numbers; returns what follows (a '/' before the next set). */
static const char *joints(const char *text, unsigned long out[ARMCTL_JOINTS])
{
    char *end = (char *)text;
    for (int j = 0; j < ARMCTL_JOINTS; j++) {
        out[j] = strtoul(text, &end, 10);
        text = end + 1;
    }
    return end;
}

/* The payload the vector's fields describe, packed independently of armctl_protocol.c. */
static uint8_t expected_payload(uint8_t type, const fields_t *f, uint8_t *out)
{
    uint8_t *p = out;
    unsigned long j4[ARMCTL_JOINTS];
    unsigned long lo[ARMCTL_JOINTS];
    unsigned long hi[ARMCTL_JOINTS];
    switch (type) {
    case ARMCTL_SET_TARGETS:
        joints(field(f, "pulses_us"), j4);
        for (int j = 0; j < ARMCTL_JOINTS; j++) {
            p = put16(p, j4[j]);
        }
        break;
    case ARMCTL_CONFIGURE:
        p = put16(p, strtoul(field(f, "watchdog_ms"), NULL, 10));
        joints(field(f, "min_us"), lo);
        joints(field(f, "max_us"), hi);
        for (int j = 0; j < ARMCTL_JOINTS; j++) {
            p = put16(put16(p, lo[j]), hi[j]);
        }
        break;
    case ARMCTL_QUEUE_TARGETS: {
        p = put32(p, strtoul(field(f, "first_frame"), NULL, 10));
        uint8_t *count = p++;
        *count = 0;
        for (const char *text = field(f, "pulses_us"); *text != '\0'; (*count)++) {
            const char *rest = joints(text, j4);
            for (int j = 0; j < ARMCTL_JOINTS; j++) {
                p = put16(p, j4[j]);
            }
            text = *rest == '/' ? rest + 1 : rest;
        }
        break;
    }
    case ARMCTL_CLOCK:
        p = put16(put32(p, strtoul(field(f, "frame"), NULL, 10)), strtoul(field(f, "tick_us"), NULL, 10));
        break;
    case ARMCTL_HELLO: {
        const char *id = field(f, "build_id");
        const char *queue_len = optional_field(f, "queue_len"); /* absent in a v1 HELLO */
        *p++ = (uint8_t)strtoul(field(f, "protocol_version"), NULL, 10);
        *p++ = (uint8_t)strtoul(field(f, "joint_count"), NULL, 10);
        memset(p, 0, ARMCTL_BUILD_ID_LEN);
        memcpy(p, id, strlen(id));
        p += ARMCTL_BUILD_ID_LEN;
        if (queue_len != NULL) {
            *p++ = (uint8_t)strtoul(queue_len, NULL, 10);
        }
        break;
    }
    case ARMCTL_STATE: {
        const char *frame = optional_field(f, "frame"); /* absent in a v1 STATE */
        joints(field(f, "pulses_us"), j4);
        for (int j = 0; j < ARMCTL_JOINTS; j++) {
            p = put16(p, j4[j]);
        }
        *p++ = (uint8_t)strtoul(field(f, "flags"), NULL, 10);
        if (frame != NULL) {
            p = put32(p, strtoul(frame, NULL, 10));
            p = put16(p, strtoul(field(f, "tick_us"), NULL, 10));
            *p++ = (uint8_t)strtoul(field(f, "queued"), NULL, 10);
            *p++ = (uint8_t)strtoul(field(f, "ahead"), NULL, 10);
        }
        p = put32(p, strtoul(field(f, "frames_good"), NULL, 10));
        p = put32(p, strtoul(field(f, "crc_errors"), NULL, 10));
        p = put32(p, strtoul(field(f, "framing_errors"), NULL, 10));
        p = put32(p, strtoul(field(f, "overruns"), NULL, 10));
        if (frame != NULL) {
            p = put32(p, strtoul(field(f, "late"), NULL, 10));
            p = put32(p, strtoul(field(f, "early"), NULL, 10));
            p = put32(p, strtoul(field(f, "underruns"), NULL, 10));
        }
        p = put16(p, strtoul(field(f, "last_seq"), NULL, 10));
        break;
    }
    case ARMCTL_ERROR:
        *p++ = (uint8_t)strtoul(field(f, "code"), NULL, 10);
        p = put16(p, strtoul(field(f, "seq"), NULL, 10));
        break;
    default:
        break;
    }
    return (uint8_t)(p - out);
}

typedef struct {
    int frames;
    int framing;
    int crc;
    armctl_frame_t last;
} rx_tally_t;

static rx_tally_t feed_rx(armctl_rx_t *rx, const uint8_t *wire, int n)
{
    rx_tally_t t = {0};
    for (int i = 0; i < n; i++) {
        armctl_frame_t frame;
        switch (armctl_rx_byte(rx, wire[i], &frame)) {
        case ARMCTL_RX_FRAME:
            t.frames++;
            t.last = frame;
            break;
        case ARMCTL_RX_FRAMING:
            t.framing++;
            break;
        case ARMCTL_RX_CRC:
            t.crc++;
            break;
        default:
            break;
        }
    }
    return t;
}

static void feed_device(armctl_device_t *dev, const uint8_t *wire, size_t n, uint32_t now_ms)
{
    for (size_t i = 0; i < n; i++) {
        armctl_device_rx_byte(dev, wire[i], now_ms);
    }
}

/* Encode and feed a host->device frame. */
static void send_to(armctl_device_t *dev, uint8_t type, uint16_t seq, const uint8_t *payload,
                    uint8_t len, uint32_t now_ms)
{
    uint8_t wire[ARMCTL_MAX_WIRE];
    feed_device(dev, wire, armctl_encode_frame(type, seq, payload, len, wire), now_ms);
}

static void send_targets(armctl_device_t *dev, uint16_t seq, uint16_t a, uint16_t b, uint16_t c,
                         uint16_t d, uint32_t now_ms)
{
    uint8_t p[ARMCTL_SET_TARGETS_LEN];
    put16(put16(put16(put16(p, a), b), c), d);
    send_to(dev, ARMCTL_SET_TARGETS, seq, p, sizeof p, now_ms);
}

static void send_configure(armctl_device_t *dev, uint16_t seq, uint16_t wd, uint16_t lo,
                           uint16_t hi, uint32_t now_ms)
{
    uint8_t p[ARMCTL_CONFIGURE_LEN];
    uint8_t *q = put16(p, wd);
    for (int j = 0; j < ARMCTL_JOINTS; j++) {
        q = put16(put16(q, lo), hi);
    }
    send_to(dev, ARMCTL_CONFIGURE, seq, p, sizeof p, now_ms);
}

static const armctl_frame_t *last_reply(const recorder_t *r)
{
    static const armctl_frame_t none = {0};
    return r->reply_count > 0 ? &r->replies[r->reply_count - 1] : &none;
}

/* Check that the device's latest reply is an ERROR with the given code for seq. */
static void expect_error(const recorder_t *r, uint8_t code, uint16_t seq, const char *what)
{
    const armctl_frame_t *e = last_reply(r);
    CHECK(e->type == ARMCTL_ERROR && e->len == ARMCTL_ERROR_LEN && e->payload[0] == code &&
              le16(e->payload + 1) == seq && e->seq == seq,
          "%s: want ERROR %u for seq %u, got type 0x%02x", what, code, seq, e->type);
}

static void expect_state(const recorder_t *r, uint16_t seq, uint8_t flags, const char *what)
{
    const armctl_frame_t *s = last_reply(r);
    CHECK(s->type == ARMCTL_STATE && s->len == ARMCTL_STATE_LEN && s->seq == seq &&
              s->payload[8] == flags,
          "%s: want STATE seq %u flags %u, got type 0x%02x seq %u flags %u", what, seq, flags,
          s->type, s->seq, s->payload[8]);
}

/* --- vectors ------------------------------------------------------------------------------- */

static void check_ok_vector(const char *name, const uint8_t *wire, int n, const fields_t *f,
                            int type, uint16_t seq)
{
    uint8_t payload[ARMCTL_MAX_PAYLOAD];
    uint8_t len = expected_payload((uint8_t)type, f, payload);

    armctl_rx_t rx;
    armctl_rx_init(&rx);
    rx_tally_t t = feed_rx(&rx, wire, n);
    CHECK(t.frames == 1 && t.framing == 0 && t.crc == 0, "%s: rx tally %d/%d/%d", name, t.frames,
          t.framing, t.crc);
    CHECK(t.last.type == type && t.last.seq == seq && t.last.len == len &&
              memcmp(t.last.payload, payload, len) == 0,
          "%s: decoded frame differs", name);

    uint8_t encoded[ARMCTL_MAX_WIRE];
    uint8_t en = armctl_encode_frame((uint8_t)type, seq, payload, len, encoded);
    CHECK(en == n && memcmp(encoded, wire, (size_t)n) == 0, "%s: C encoding differs", name);

    armctl_device_t dev;
    recorder_t rec;
    recorder_start(&rec, &dev, "dev", 0);
    uint8_t packed[ARMCTL_MAX_PAYLOAD];
    /* Until the firmware speaks v2 it packs only v1's STATE and HELLO. */
    if (type == ARMCTL_STATE && len == ARMCTL_STATE_LEN) {
        for (int j = 0; j < ARMCTL_JOINTS; j++) {
            dev.pulses_us[j] = le16(payload + 2 * j);
        }
        dev.flags = payload[8];
        dev.rx.frames_good = le32(payload + 9);
        dev.rx.crc_errors = le32(payload + 13);
        dev.rx.framing_errors = le32(payload + 17);
        dev.rx.overruns = le32(payload + 21);
        dev.last_seq = le16(payload + 25);
        CHECK(armctl_pack_state(&dev, packed) == len && memcmp(packed, payload, len) == 0,
              "%s: armctl_pack_state differs", name);
    } else if (type == ARMCTL_HELLO && len == ARMCTL_HELLO_LEN) {
        recorder_start(&rec, &dev, field(f, "build_id"), 0);
        CHECK(armctl_pack_hello(&dev, packed) == len && memcmp(packed, payload, len) == 0,
              "%s: armctl_pack_hello differs", name);
    } else if (type == ARMCTL_ERROR) {
        CHECK(armctl_pack_error(payload[0], le16(payload + 1), packed) == len &&
                  memcmp(packed, payload, len) == 0,
              "%s: armctl_pack_error differs", name);
    }

    /* What the device does with it. */
    recorder_start(&rec, &dev, "dev", 0);
    feed_device(&dev, wire, (size_t)n, 1);
    CHECK(rec.bad_replies == 0 && rec.reply_count == 1, "%s: %d replies", name, rec.reply_count);
    const armctl_frame_t *r = last_reply(&rec);
    switch (type) {
    case ARMCTL_PING:
        CHECK(r->type == ARMCTL_PONG && r->seq == seq && r->len == 0, "%s: no PONG", name);
        break;
    case ARMCTL_HELLO_REQ:
        CHECK(r->type == ARMCTL_HELLO && r->seq == seq && r->payload[0] == 1 &&
                  r->payload[1] == ARMCTL_JOINTS && memcmp(r->payload + 2, "dev\0\0\0\0\0", 8) == 0,
              "%s: bad HELLO", name);
        break;
    case ARMCTL_SET_TARGETS:
        expect_state(&rec, seq, 0, name);
        CHECK(rec.pulse_calls == 1, "%s: %d pulse updates", name, rec.pulse_calls);
        for (int j = 0; j < ARMCTL_JOINTS; j++) {
            uint16_t want = le16(payload + 2 * j);
            want = want < ARMCTL_DEFAULT_MIN_US ? ARMCTL_DEFAULT_MIN_US
                   : want > ARMCTL_DEFAULT_MAX_US ? ARMCTL_DEFAULT_MAX_US
                                                  : want;
            CHECK(rec.pulses[j] == want && le16(r->payload + 2 * j) == want,
                  "%s: joint %d pulse %u, want %u", name, j, rec.pulses[j], want);
        }
        CHECK(le16(r->payload + 25) == seq, "%s: last_seq", name);
        break;
    case ARMCTL_ESTOP:
        expect_state(&rec, seq, ARMCTL_FLAG_ESTOP | ARMCTL_FLAG_UNARMED, name);
        break;
    case ARMCTL_RESET:
        expect_state(&rec, seq, ARMCTL_FLAG_UNARMED, name);
        break;
    case ARMCTL_CONFIGURE:
        expect_state(&rec, seq, ARMCTL_FLAG_UNARMED, name);
        CHECK(dev.watchdog_ms == le16(payload) && dev.min_us[3] == le16(payload + 14) &&
                  dev.max_us[3] == le16(payload + 16),
              "%s: configuration not applied", name);
        break;
    default: /* device->host types are not for the device */
        expect_error(&rec, ARMCTL_ERR_UNKNOWN_TYPE, seq, name);
        break;
    }
    if (type != ARMCTL_SET_TARGETS) {
        CHECK(rec.pulse_calls == 0, "%s: pulses changed", name);
    }
}

static void check_error_vector(const char *name, const uint8_t *wire, int n, const char *kind,
                               unsigned long overruns)
{
    armctl_rx_t rx;
    armctl_rx_init(&rx);
    rx_tally_t t = feed_rx(&rx, wire, n);
    int protocol = strcmp(kind, "type") == 0 || strcmp(kind, "length") == 0;
    int want_framing = strcmp(kind, "framing") == 0;
    int want_crc = strcmp(kind, "crc") == 0;
    CHECK(t.frames == protocol && t.framing == want_framing && t.crc == want_crc,
          "%s: rx tally %d/%d/%d for %s", name, t.frames, t.framing, t.crc, kind);
    CHECK(rx.frames_good == (uint32_t)protocol && rx.framing_errors == (uint32_t)want_framing &&
              rx.crc_errors == (uint32_t)want_crc && rx.overruns == overruns,
          "%s: counters %lu/%lu/%lu/%lu", name, (unsigned long)rx.frames_good,
          (unsigned long)rx.crc_errors, (unsigned long)rx.framing_errors,
          (unsigned long)rx.overruns);

    armctl_device_t dev;
    recorder_t rec;
    recorder_start(&rec, &dev, "dev", 0);
    feed_device(&dev, wire, (size_t)n, 1);
    CHECK(rec.pulse_calls == 0, "%s: pulses changed", name);
    if (protocol) {
        CHECK(rec.reply_count == 1, "%s: %d replies", name, rec.reply_count);
        uint8_t code = strcmp(kind, "type") == 0 ? ARMCTL_ERR_UNKNOWN_TYPE : ARMCTL_ERR_BAD_LENGTH;
        if (t.last.type & 0x80) {
            code = ARMCTL_ERR_UNKNOWN_TYPE; /* a device handles no device->host type, whatever its length */
        }
        if (t.last.type == ARMCTL_CLOCK_REQ || t.last.type == ARMCTL_QUEUE_TARGETS) {
            code = ARMCTL_ERR_UNKNOWN_TYPE; /* until the firmware speaks v2 */
        }
        expect_error(&rec, code, t.last.seq, name);
    } else {
        CHECK(rec.reply_count == 0, "%s: corrupted frame answered", name);
    }
}

static int run_vectors(const char *path)
{
    FILE *fp = fopen(path, "r");
    if (fp == NULL) {
        perror(path);
        exit(2);
    }
    char line[LINE_MAX_LEN];
    int count = 0;
    while (fgets(line, sizeof line, fp) != NULL) {
        fields_t f = {0};
        for (char *tok = strtok(line, " \t\r\n"); tok != NULL && f.n < MAX_TOKENS;
             tok = strtok(NULL, " \t\r\n")) {
            f.tok[f.n++] = tok;
        }
        if (f.n == 0 || f.tok[0][0] == '#') {
            continue;
        }
        uint8_t wire[256];
        if (strcmp(f.tok[0], "queue") == 0) {
            continue; /* the queue rules: the firmware runs them once it speaks v2 */
        }
        if (strcmp(f.tok[0], "crc") == 0 && f.n == 3) {
            int n = strcmp(f.tok[1], "-") == 0 ? 0 : parse_hex(f.tok[1], wire, sizeof wire);
            unsigned long want = strtoul(f.tok[2], NULL, 16);
            CHECK(n >= 0 && armctl_crc16(wire, (size_t)n) == want, "crc of %s", f.tok[1]);
            count++;
            continue;
        }
        CHECK(strcmp(f.tok[0], "frame") == 0 && f.n >= 4, "bad vector line starting %s",
              f.tok[0]);
        const char *name = f.tok[1];
        int n = parse_hex(f.tok[2], wire, sizeof wire);
        CHECK(n > 0 && wire[n - 1] == 0, "%s: bad hex", name);
        if (n <= 0) {
            continue;
        }
        const char *result = f.tok[3];
        if (strcmp(result, "ok") == 0) {
            int type = type_from_name(f.tok[4]);
            CHECK(type >= 0, "%s: unknown type %s", name, f.tok[4]);
            fields_t kv = {.n = f.n - 6};
            memcpy(kv.tok, f.tok + 6, sizeof(char *) * (size_t)kv.n);
            check_ok_vector(name, wire, n, &kv, type, (uint16_t)strtoul(f.tok[5], NULL, 10));
        } else if (strcmp(result, "error") == 0) {
            unsigned long overruns =
                f.n > 5 ? strtoul(f.tok[5] + strlen("overruns="), NULL, 10) : 0;
            check_error_vector(name, wire, n, f.tok[4], overruns);
        } else {
            CHECK(strcmp(result, "none") == 0, "%s: unknown result %s", name, result);
            armctl_rx_t rx;
            armctl_rx_init(&rx);
            rx_tally_t t = feed_rx(&rx, wire, n);
            CHECK(t.frames + t.framing + t.crc == 0 && rx.overruns == 0, "%s: counted", name);
        }
        count++;
    }
    fclose(fp);
    return count;
}

/* --- behaviour ----------------------------------------------------------------------------- */

static void test_power_up_is_unarmed_and_reports_periodically(void)
{
    armctl_device_t dev;
    recorder_t rec;
    recorder_start(&rec, &dev, "dev", 1000);
    for (uint32_t t = 1000; t < 1050; t++) {
        armctl_device_poll(&dev, t);
    }
    CHECK(rec.reply_count == 0, "STATE before 50 ms");
    armctl_device_poll(&dev, 1050);
    expect_state(&rec, 0, ARMCTL_FLAG_UNARMED, "first unsolicited STATE");
    for (int j = 0; j < ARMCTL_JOINTS; j++) {
        CHECK(le16(last_reply(&rec)->payload + 2 * j) == 0, "joint %d pulsed before arming", j);
    }
    armctl_device_poll(&dev, 1099);
    CHECK(rec.reply_count == 1, "STATE too early");
    armctl_device_poll(&dev, 1100);
    expect_state(&rec, 1, ARMCTL_FLAG_UNARMED, "second unsolicited STATE");
    for (uint32_t t = 1100; t < 20000; t += 10) {
        armctl_device_poll(&dev, t);
    }
    CHECK(!(dev.flags & ARMCTL_FLAG_WATCHDOG), "watchdog tripped while unarmed");
    CHECK(rec.pulse_calls == 0, "pulses before the first SET_TARGETS");
}

static void test_set_targets_arms_and_clamps(void)
{
    armctl_device_t dev;
    recorder_t rec;
    recorder_start(&rec, &dev, "dev", 0);
    send_targets(&dev, 7, 500, 1500, 2500, 1999, 10);
    expect_state(&rec, 7, 0, "arming STATE");
    CHECK(rec.pulses[0] == 1000 && rec.pulses[1] == 1500 && rec.pulses[2] == 2000 &&
              rec.pulses[3] == 1999,
          "clamped pulses %u %u %u %u", rec.pulses[0], rec.pulses[1], rec.pulses[2],
          rec.pulses[3]);
    CHECK(le16(last_reply(&rec)->payload + 25) == 7, "last_seq");
    send_targets(&dev, 0xFFFF, 1200, 1200, 1200, 1200, 20);
    CHECK(le16(last_reply(&rec)->payload + 25) == 0xFFFF && dev.last_seq == 0xFFFF, "seq 65535");
    send_targets(&dev, 0, 1300, 1300, 1300, 1300, 30);
    CHECK(dev.last_seq == 0 && rec.pulses[0] == 1300, "seq wrapped to 0");
}

static void test_watchdog_holds_and_clears(void)
{
    armctl_device_t dev;
    recorder_t rec;
    recorder_start(&rec, &dev, "dev", 0);
    send_targets(&dev, 1, 1100, 1200, 1300, 1400, 100);
    for (uint32_t t = 100; t <= 600; t += 5) {
        armctl_device_poll(&dev, t);
    }
    CHECK(!(dev.flags & ARMCTL_FLAG_WATCHDOG), "tripped at exactly the timeout");
    int before = rec.reply_count;
    armctl_device_poll(&dev, 601);
    CHECK(rec.reply_count == before + 1, "no STATE on trip");
    CHECK(last_reply(&rec)->payload[8] == ARMCTL_FLAG_WATCHDOG, "watchdog flag not reported");
    CHECK(rec.pulse_calls == 1 && dev.pulses_us[2] == 1300, "servos not held");
    send_to(&dev, ARMCTL_PING, 2, NULL, 0, 700);
    CHECK(dev.flags & ARMCTL_FLAG_WATCHDOG, "PING cleared the watchdog");
    send_targets(&dev, 3, 1500, 1500, 1500, 1500, 800);
    expect_state(&rec, 3, 0, "SET_TARGETS after trip");
    /* Any good frame restarts the timer: PINGs every 400 ms keep it quiet. */
    for (uint32_t t = 800; t < 3000; t += 400) {
        send_to(&dev, ARMCTL_PING, 4, NULL, 0, t);
        armctl_device_poll(&dev, t + 399);
    }
    CHECK(!(dev.flags & ARMCTL_FLAG_WATCHDOG), "tripped despite traffic");
    armctl_device_poll(&dev, 3000);
    armctl_device_poll(&dev, 5000);
    CHECK(dev.flags & ARMCTL_FLAG_WATCHDOG, "no trip after silence");
    send_to(&dev, ARMCTL_RESET, 5, NULL, 0, 5001);
    expect_state(&rec, 5, 0, "RESET clears the watchdog");
}

static void test_estop_latches_until_reset(void)
{
    armctl_device_t dev;
    recorder_t rec;
    recorder_start(&rec, &dev, "dev", 0);
    send_targets(&dev, 1, 1100, 1200, 1300, 1400, 0);
    send_to(&dev, ARMCTL_ESTOP, 2, NULL, 0, 1);
    expect_state(&rec, 2, ARMCTL_FLAG_ESTOP, "ESTOP");
    send_targets(&dev, 3, 1900, 1900, 1900, 1900, 2);
    expect_error(&rec, ARMCTL_ERR_ESTOP, 3, "SET_TARGETS in e-stop");
    send_configure(&dev, 4, 500, 1000, 2000, 3);
    expect_error(&rec, ARMCTL_ERR_ESTOP, 4, "CONFIGURE in e-stop");
    CHECK(rec.pulse_calls == 1 && dev.pulses_us[0] == 1100, "pulses moved in e-stop");
    send_to(&dev, ARMCTL_RESET, 5, NULL, 0, 4);
    expect_state(&rec, 5, 0, "RESET");
    CHECK(rec.pulse_calls == 1 && dev.pulses_us[3] == 1400, "RESET moved a servo");
    send_targets(&dev, 6, 1900, 1900, 1900, 1900, 5);
    expect_state(&rec, 6, 0, "SET_TARGETS after RESET");
    CHECK(rec.pulse_calls == 2 && rec.pulses[0] == 1900, "not applied after RESET");
    CHECK(dev.last_seq == 6, "last_seq after RESET");
}

static void test_configure(void)
{
    armctl_device_t dev;
    recorder_t rec;
    recorder_start(&rec, &dev, "dev", 0);
    const uint16_t bad[][3] = {
        {49, 1000, 2000}, {10001, 1000, 2000}, {500, 399, 2000},
        {500, 1000, 2601}, {500, 1600, 1500}, {0, 1000, 2000},
    };
    for (size_t i = 0; i < sizeof bad / sizeof bad[0]; i++) {
        send_configure(&dev, (uint16_t)(10 + i), bad[i][0], bad[i][1], bad[i][2], 1);
        expect_error(&rec, ARMCTL_ERR_BAD_CONFIGURE, (uint16_t)(10 + i), "bad CONFIGURE");
        CHECK(dev.watchdog_ms == 500 && dev.min_us[0] == 1000 && dev.max_us[0] == 2000,
              "bad CONFIGURE %zu changed the configuration", i);
    }
    send_configure(&dev, 20, 50, 400, 2600, 2);
    expect_state(&rec, 20, ARMCTL_FLAG_UNARMED, "extreme CONFIGURE accepted");
    CHECK(rec.pulse_calls == 0, "CONFIGURE pulsed an unarmed servo");
    send_targets(&dev, 21, 450, 2550, 1500, 1500, 3);
    CHECK(rec.pulses[0] == 450 && rec.pulses[1] == 2550, "wide range not used");
    send_configure(&dev, 22, 1000, 1000, 2000, 4);
    expect_state(&rec, 22, 0, "narrowing CONFIGURE");
    CHECK(rec.pulse_calls == 2 && rec.pulses[0] == 1000 && rec.pulses[1] == 2000 &&
              rec.pulses[2] == 1500,
          "held pulses not moved into the new range");
    armctl_device_poll(&dev, 1004);
    CHECK(!(dev.flags & ARMCTL_FLAG_WATCHDOG), "new 1000 ms timeout not used");
    armctl_device_poll(&dev, 1005);
    CHECK(dev.flags & ARMCTL_FLAG_WATCHDOG, "new 1000 ms timeout not used");
}

static void test_replies_postpone_the_periodic_state(void)
{
    armctl_device_t dev;
    recorder_t rec;
    recorder_start(&rec, &dev, "dev", 0);
    send_targets(&dev, 1, 1500, 1500, 1500, 1500, 30);
    int before = rec.reply_count;
    armctl_device_poll(&dev, 79);
    CHECK(rec.reply_count == before, "unsolicited STATE 49 ms after a reply");
    armctl_device_poll(&dev, 80);
    expect_state(&rec, 0, 0, "unsolicited STATE 50 ms after a reply");
    send_to(&dev, ARMCTL_PING, 2, NULL, 0, 100);
    armctl_device_poll(&dev, 130);
    CHECK(last_reply(&rec)->type == ARMCTL_STATE && last_reply(&rec)->seq == 1,
          "PONG must not postpone STATE");
}

static void test_lost_bytes_spoil_the_frame(void)
{
    armctl_device_t dev;
    recorder_t rec;
    recorder_start(&rec, &dev, "dev", 0);
    uint8_t p[ARMCTL_SET_TARGETS_LEN] = {0xdc, 0x05, 0xdc, 0x05, 0xdc, 0x05, 0xdc, 0x05};
    uint8_t wire[ARMCTL_MAX_WIRE];
    uint8_t n = armctl_encode_frame(ARMCTL_SET_TARGETS, 1, p, sizeof p, wire);
    feed_device(&dev, wire, 5, 0);
    armctl_device_rx_lost(&dev, 3);
    feed_device(&dev, wire + 5, (size_t)(n - 5), 0);
    CHECK(rec.pulse_calls == 0 && rec.reply_count == 0, "spoiled frame applied");
    CHECK(dev.rx.overruns == 3 && dev.rx.framing_errors == 1, "lost bytes not counted");
    feed_device(&dev, wire, n, 0);
    CHECK(rec.pulse_calls == 1 && dev.rx.frames_good == 1, "next frame not applied");
}

static void test_long_garbage_never_overflows(void)
{
    armctl_device_t dev;
    recorder_t rec;
    recorder_start(&rec, &dev, "dev", 0);
    for (int i = 0; i < 1000; i++) {
        armctl_device_rx_byte(&dev, (uint8_t)(1 + i % 255), 0);
    }
    CHECK(dev.rx.len == ARMCTL_MAX_ENCODED, "buffer length %u", dev.rx.len);
    armctl_device_rx_byte(&dev, 0, 0);
    CHECK(dev.rx.overruns == 1000 - ARMCTL_MAX_ENCODED && dev.rx.framing_errors == 1,
          "overrun accounting %lu", (unsigned long)dev.rx.overruns);
    send_to(&dev, ARMCTL_PING, 9, NULL, 0, 0);
    CHECK(last_reply(&rec)->type == ARMCTL_PONG && last_reply(&rec)->seq == 9, "no resync");
}

static void test_cobs_round_trip(void)
{
    uint8_t in[600];
    uint8_t enc[620];
    uint8_t dec[620];
    uint32_t x = 12345;
    for (size_t len = 0; len <= sizeof in; len += (len < 300 ? 1 : 37)) {
        for (int pattern = 0; pattern < 3; pattern++) {
            for (size_t i = 0; i < len; i++) {
                x = x * 1103515245u + 12345u;
                uint8_t r = (uint8_t)(x >> 16);
                in[i] = pattern == 0 ? r : pattern == 1 ? (uint8_t)(r | 1) : (uint8_t)(r & 0x80);
            }
            size_t n = armctl_cobs_encode(in, len, enc);
            CHECK(n >= len + 1 && n <= len + len / 254 + 1, "encoded length %zu for %zu", n, len);
            CHECK(memchr(enc, 0, n) == NULL, "zero in COBS output");
            size_t m = 0;
            CHECK(armctl_cobs_decode(enc, n, dec, &m) == 0 && m == len &&
                      memcmp(dec, in, len) == 0,
                  "COBS round trip of %zu bytes (pattern %d)", len, pattern);
        }
    }
}

int main(int argc, char **argv)
{
    if (argc != 2) {
        fprintf(stderr, "usage: %s vectors.txt\n", argv[0]);
        return 2;
    }
    int vectors = run_vectors(argv[1]);
    CHECK(vectors >= 40, "only %d vectors", vectors);
    test_power_up_is_unarmed_and_reports_periodically();
    test_set_targets_arms_and_clamps();
    test_watchdog_holds_and_clears();
    test_estop_latches_until_reset();
    test_configure();
    test_replies_postpone_the_periodic_state();
    test_lost_bytes_spoil_the_frame();
    test_long_garbage_never_overflows();
    test_cobs_round_trip();
    if (failures != 0) {
        fprintf(stderr, "test_protocol: %d failures\n", failures);
        return 1;
    }
    printf("test_protocol: %d vectors and 9 behaviour tests passed\n", vectors);
    return 0;
}
