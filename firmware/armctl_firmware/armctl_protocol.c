/* armctl serial protocol, device side. See armctl_protocol.h and docs/serial-protocol.md. */
#include "armctl_protocol.h"

#include <string.h>

uint16_t armctl_crc16(const uint8_t *data, size_t len)
{
    uint16_t crc = 0;
    for (size_t i = 0; i < len; i++) {
        crc ^= (uint16_t)data[i] << 8;
        for (uint8_t bit = 0; bit < 8; bit++) {
            crc = (crc & 0x8000u) ? (uint16_t)((crc << 1) ^ 0x1021u) : (uint16_t)(crc << 1);
        }
    }
    return crc;
}

size_t armctl_cobs_encode(const uint8_t *in, size_t len, uint8_t *out)
{
    size_t i = 0;
    size_t o = 0;
    for (;;) {
        size_t code_at = o++;
        uint8_t code = 1;
        while (i < len && in[i] != 0 && code < 0xFF) {
            out[o++] = in[i++];
            code++;
        }
        out[code_at] = code;
        if (i == len) {
            return o; /* a full 0xFF block at the very end needs no closing block */
        }
        if (code != 0xFF) {
            i++; /* the zero this block stands for */
        }
    }
}

int armctl_cobs_decode(const uint8_t *in, size_t len, uint8_t *out, size_t *out_len)
{
    size_t i = 0;
    size_t o = 0;
    while (i < len) {
        uint8_t code = in[i++];
        if (code == 0 || (size_t)(code - 1) > len - i) {
            return -1;
        }
        for (uint8_t k = 1; k < code; k++) {
            uint8_t b = in[i++];
            if (b == 0) {
                return -1;
            }
            out[o++] = b;
        }
        if (code != 0xFF && i < len) {
            out[o++] = 0;
        }
    }
    *out_len = o;
    return 0;
}

static void put_u16(uint8_t *p, uint16_t v)
{
    p[0] = (uint8_t)v;
    p[1] = (uint8_t)(v >> 8);
}

static void put_u32(uint8_t *p, uint32_t v)
{
    put_u16(p, (uint16_t)v);
    put_u16(p + 2, (uint16_t)(v >> 16));
}

static uint16_t get_u16(const uint8_t *p)
{
    return (uint16_t)(p[0] | ((uint16_t)p[1] << 8));
}

uint8_t armctl_encode_frame(uint8_t type, uint16_t seq, const uint8_t *payload, uint8_t len,
                            uint8_t *out)
{
    uint8_t raw[ARMCTL_MAX_FRAME];
    if (len > ARMCTL_MAX_PAYLOAD) {
        len = ARMCTL_MAX_PAYLOAD;
    }
    raw[0] = type;
    put_u16(raw + 1, seq);
    if (len > 0) {
        memcpy(raw + 3, payload, len);
    }
    put_u16(raw + 3 + len, armctl_crc16(raw, (size_t)3 + len));
    size_t n = armctl_cobs_encode(raw, (size_t)len + ARMCTL_MIN_FRAME, out);
    out[n] = 0;
    return (uint8_t)(n + 1);
}

void armctl_rx_init(armctl_rx_t *rx)
{
    memset(rx, 0, sizeof *rx);
}

armctl_rx_result_t armctl_rx_byte(armctl_rx_t *rx, uint8_t byte, armctl_frame_t *frame)
{
    if (byte != 0) {
        if (rx->len < ARMCTL_MAX_ENCODED) {
            rx->buf[rx->len++] = byte;
        } else {
            rx->spoiled = 1;
            rx->overruns++;
        }
        return ARMCTL_RX_PENDING;
    }
    uint8_t len = rx->len;
    uint8_t spoiled = rx->spoiled;
    rx->len = 0;
    rx->spoiled = 0;
    if (spoiled) {
        rx->framing_errors++;
        return ARMCTL_RX_FRAMING;
    }
    if (len == 0) {
        return ARMCTL_RX_PENDING;
    }
    uint8_t raw[ARMCTL_MAX_ENCODED];
    size_t n;
    if (armctl_cobs_decode(rx->buf, len, raw, &n) != 0 || n < ARMCTL_MIN_FRAME ||
        n > ARMCTL_MAX_FRAME) {
        rx->framing_errors++;
        return ARMCTL_RX_FRAMING;
    }
    if (armctl_crc16(raw, n - 2) != get_u16(raw + n - 2)) {
        rx->crc_errors++;
        return ARMCTL_RX_CRC;
    }
    frame->type = raw[0];
    frame->seq = get_u16(raw + 1);
    frame->len = (uint8_t)(n - ARMCTL_MIN_FRAME);
    memcpy(frame->payload, raw + 3, frame->len);
    rx->frames_good++;
    return ARMCTL_RX_FRAME;
}

void armctl_rx_lost(armctl_rx_t *rx, uint16_t count)
{
    rx->overruns += count;
    rx->spoiled = 1;
}

uint8_t armctl_pack_state(const armctl_device_t *dev, uint8_t *out)
{
    uint8_t *p = out;
    for (uint8_t j = 0; j < ARMCTL_JOINTS; j++, p += 2) {
        put_u16(p, dev->pulses_us[j]);
    }
    *p++ = dev->flags;
    put_u32(p, dev->rx.frames_good);
    put_u32(p + 4, dev->rx.crc_errors);
    put_u32(p + 8, dev->rx.framing_errors);
    put_u32(p + 12, dev->rx.overruns);
    put_u16(p + 16, dev->last_seq);
    return ARMCTL_STATE_LEN;
}

uint8_t armctl_pack_hello(const armctl_device_t *dev, uint8_t *out)
{
    out[0] = ARMCTL_PROTOCOL_VERSION;
    out[1] = ARMCTL_JOINTS;
    memcpy(out + 2, dev->build_id, ARMCTL_BUILD_ID_LEN);
    return ARMCTL_HELLO_LEN;
}

uint8_t armctl_pack_error(uint8_t code, uint16_t seq, uint8_t *out)
{
    out[0] = code;
    put_u16(out + 1, seq);
    return ARMCTL_ERROR_LEN;
}

void armctl_device_init(armctl_device_t *dev, const char *build_id, uint32_t now_ms,
                        armctl_send_fn send, armctl_pulses_fn set_pulses, void *ctx)
{
    memset(dev, 0, sizeof *dev);
    armctl_rx_init(&dev->rx);
    for (uint8_t j = 0; j < ARMCTL_JOINTS; j++) {
        dev->min_us[j] = ARMCTL_DEFAULT_MIN_US;
        dev->max_us[j] = ARMCTL_DEFAULT_MAX_US;
    }
    dev->watchdog_ms = ARMCTL_DEFAULT_WATCHDOG_MS;
    dev->flags = ARMCTL_FLAG_UNARMED;
    for (uint8_t i = 0; i < ARMCTL_BUILD_ID_LEN && build_id[i] != '\0'; i++) {
        dev->build_id[i] = build_id[i];
    }
    dev->last_rx_ms = now_ms;
    dev->last_state_ms = now_ms;
    dev->send = send;
    dev->set_pulses = set_pulses;
    dev->ctx = ctx;
}

static void send_frame(armctl_device_t *dev, uint8_t type, uint16_t seq, const uint8_t *payload,
                       uint8_t len)
{
    uint8_t wire[ARMCTL_MAX_WIRE];
    dev->send(dev->ctx, wire, armctl_encode_frame(type, seq, payload, len, wire));
}

static void send_state(armctl_device_t *dev, uint16_t seq, uint32_t now_ms)
{
    uint8_t payload[ARMCTL_STATE_LEN];
    send_frame(dev, ARMCTL_STATE, seq, payload, armctl_pack_state(dev, payload));
    dev->last_state_ms = now_ms;
}

static void send_error(armctl_device_t *dev, uint8_t code, uint16_t seq)
{
    uint8_t payload[ARMCTL_ERROR_LEN];
    send_frame(dev, ARMCTL_ERROR, seq, payload, armctl_pack_error(code, seq, payload));
}

static uint16_t clamp(uint16_t v, uint16_t lo, uint16_t hi)
{
    return v < lo ? lo : (v > hi ? hi : v);
}

static int8_t expected_length(uint8_t type)
{
    switch (type) {
    case ARMCTL_PING:
    case ARMCTL_HELLO_REQ:
    case ARMCTL_ESTOP:
    case ARMCTL_RESET:
        return 0;
    case ARMCTL_SET_TARGETS:
        return ARMCTL_SET_TARGETS_LEN;
    case ARMCTL_CONFIGURE:
        return ARMCTL_CONFIGURE_LEN;
    default:
        return -1;
    }
}

static void apply_targets(armctl_device_t *dev, const armctl_frame_t *f, uint32_t now_ms)
{
    for (uint8_t j = 0; j < ARMCTL_JOINTS; j++) {
        dev->pulses_us[j] = clamp(get_u16(f->payload + 2 * j), dev->min_us[j], dev->max_us[j]);
    }
    dev->flags &= (uint8_t)~(ARMCTL_FLAG_UNARMED | ARMCTL_FLAG_WATCHDOG);
    dev->last_seq = f->seq;
    dev->set_pulses(dev->ctx, dev->pulses_us);
    send_state(dev, f->seq, now_ms);
}

static int configure_ok(const armctl_frame_t *f)
{
    uint16_t wd = get_u16(f->payload);
    if (wd < ARMCTL_WATCHDOG_MIN_MS || wd > ARMCTL_WATCHDOG_MAX_MS) {
        return 0;
    }
    for (uint8_t j = 0; j < ARMCTL_JOINTS; j++) {
        uint16_t lo = get_u16(f->payload + 2 + 4 * j);
        uint16_t hi = get_u16(f->payload + 4 + 4 * j);
        if (lo < ARMCTL_PULSE_LIMIT_MIN_US || lo > hi || hi > ARMCTL_PULSE_LIMIT_MAX_US) {
            return 0;
        }
    }
    return 1;
}

static void apply_configure(armctl_device_t *dev, const armctl_frame_t *f, uint32_t now_ms)
{
    dev->watchdog_ms = get_u16(f->payload);
    uint8_t moved = 0;
    for (uint8_t j = 0; j < ARMCTL_JOINTS; j++) {
        dev->min_us[j] = get_u16(f->payload + 2 + 4 * j);
        dev->max_us[j] = get_u16(f->payload + 4 + 4 * j);
        if (dev->pulses_us[j] != 0) {
            uint16_t held = clamp(dev->pulses_us[j], dev->min_us[j], dev->max_us[j]);
            moved |= (uint8_t)(held != dev->pulses_us[j]);
            dev->pulses_us[j] = held;
        }
    }
    if (moved) {
        dev->set_pulses(dev->ctx, dev->pulses_us);
    }
    send_state(dev, f->seq, now_ms);
}

static void dispatch(armctl_device_t *dev, const armctl_frame_t *f, uint32_t now_ms)
{
    int8_t want = expected_length(f->type);
    if (want < 0) {
        send_error(dev, ARMCTL_ERR_UNKNOWN_TYPE, f->seq);
        return;
    }
    if (f->len != (uint8_t)want) {
        send_error(dev, ARMCTL_ERR_BAD_LENGTH, f->seq);
        return;
    }
    uint8_t payload[ARMCTL_HELLO_LEN];
    switch (f->type) {
    case ARMCTL_PING:
        send_frame(dev, ARMCTL_PONG, f->seq, NULL, 0);
        break;
    case ARMCTL_HELLO_REQ:
        send_frame(dev, ARMCTL_HELLO, f->seq, payload, armctl_pack_hello(dev, payload));
        break;
    case ARMCTL_SET_TARGETS:
        if (dev->flags & ARMCTL_FLAG_ESTOP) {
            send_error(dev, ARMCTL_ERR_ESTOP, f->seq);
        } else {
            apply_targets(dev, f, now_ms);
        }
        break;
    case ARMCTL_ESTOP:
        dev->flags |= ARMCTL_FLAG_ESTOP;
        send_state(dev, f->seq, now_ms);
        break;
    case ARMCTL_RESET:
        dev->flags &= (uint8_t)~(ARMCTL_FLAG_ESTOP | ARMCTL_FLAG_WATCHDOG);
        send_state(dev, f->seq, now_ms);
        break;
    default: /* ARMCTL_CONFIGURE: expected_length() admits no other type */
        if (dev->flags & ARMCTL_FLAG_ESTOP) {
            send_error(dev, ARMCTL_ERR_ESTOP, f->seq);
        } else if (!configure_ok(f)) {
            send_error(dev, ARMCTL_ERR_BAD_CONFIGURE, f->seq);
        } else {
            apply_configure(dev, f, now_ms);
        }
        break;
    }
}

void armctl_device_rx_byte(armctl_device_t *dev, uint8_t byte, uint32_t now_ms)
{
    armctl_frame_t frame;
    if (armctl_rx_byte(&dev->rx, byte, &frame) == ARMCTL_RX_FRAME) {
        dev->last_rx_ms = now_ms;
        dispatch(dev, &frame, now_ms);
    }
}

void armctl_device_rx_lost(armctl_device_t *dev, uint16_t count)
{
    armctl_rx_lost(&dev->rx, count);
}

void armctl_device_poll(armctl_device_t *dev, uint32_t now_ms)
{
    uint8_t armed = !(dev->flags & ARMCTL_FLAG_UNARMED);
    if (armed && !(dev->flags & ARMCTL_FLAG_WATCHDOG) &&
        (uint32_t)(now_ms - dev->last_rx_ms) > dev->watchdog_ms) {
        dev->flags |= ARMCTL_FLAG_WATCHDOG;
        send_state(dev, dev->unsolicited_seq++, now_ms);
        return;
    }
    if ((uint32_t)(now_ms - dev->last_state_ms) >= ARMCTL_STATE_PERIOD_MS) {
        send_state(dev, dev->unsolicited_seq++, now_ms);
    }
}
