/*
 * Harness self-test program for armctl_sim (ATmega328P, 16 MHz).
 *
 * Why it exists: it exercises exactly what the harness has to observe on the real firmware,
 * with known expected values, so a harness fault cannot hide behind a firmware fault.
 *  - UART0 115200 8N1 (U2X, UBRR 16): every received byte is echoed back. Reception is
 *    interrupt driven into a 128-byte ring, so bytes fed faster than the baud rate would show
 *    up as overruns (DOR) that the program reports by echoing 0xEE instead of the byte.
 *  - Timer1 runs free at clk/8 (0.5 us ticks) and a compare-A interrupt chain builds a 20 ms
 *    frame: PB1 (Uno pin 9) gets a 1472 us pulse from the OC1A compare output in hardware
 *    (set on match, then clear on match), then the interrupt bit-bangs 1000, 1500 and 2000 us
 *    pulses on PD3, PD5 and PD6 (Uno pins 3, 5, 6) one after the other, like the Arduino
 *    Servo library does.
 *  - No pulses at all until the first byte has been received ("armed by the host").
 */
#include <avr/interrupt.h>
#include <avr/io.h>
#include <stdint.h>

#define RX_RING 128u
#define OVERRUN_MARK 0xEEu

static volatile uint8_t rx_ring[RX_RING];
static volatile uint8_t rx_head;
static volatile uint8_t rx_tail;
static volatile uint8_t armed;

#define FRAME_TICKS 40000u
#define HW_PULSE_TICKS 2944u
#define COM1A_SET (_BV(COM1A1) | _BV(COM1A0))
#define COM1A_CLEAR _BV(COM1A1)

/* Software pulse sequence on port D, in Timer1 ticks of 0.5 us. */
static const uint8_t sw_pins[3] = {_BV(PD3), _BV(PD5), _BV(PD6)};
static const uint16_t sw_ticks[3] = {2000, 3000, 4000};
static uint8_t step;
static uint16_t frame_start;

ISR(USART_RX_vect)
{
	uint8_t status = UCSR0A;
	uint8_t byte = UDR0;
	if (status & _BV(DOR0))
		byte = OVERRUN_MARK;
	uint8_t next = (uint8_t)((rx_head + 1u) % RX_RING);
	if (next != rx_tail) {
		rx_ring[rx_head] = byte;
		rx_head = next;
	}
	if (!armed) {
		armed = 1;
		frame_start = (uint16_t)(TCNT1 + 1000u);
		OCR1A = frame_start;
		TCCR1A = COM1A_SET;
		TIFR1 = _BV(OCF1A);
		TIMSK1 = _BV(OCIE1A);
	}
}

/*
 * step 0: OC1A has just gone high in hardware -> let the next match clear it.
 * step 1: OC1A has just gone low -> disconnect it, start the first software pulse.
 * step 2..3: end one software pulse, start the next.
 * step 4: end the last one, arm OC1A to go high at the next frame start.
 */
ISR(TIMER1_COMPA_vect)
{
	if (step == 0) {
		TCCR1A = COM1A_CLEAR;
		OCR1A = (uint16_t)(frame_start + HW_PULSE_TICKS);
	} else if (step == 1) {
		TCCR1A = 0;
		PORTD |= sw_pins[0];
		OCR1A = (uint16_t)(OCR1A + sw_ticks[0]);
	} else if (step < 4) {
		PORTD = (uint8_t)((PORTD & ~sw_pins[step - 2]) | sw_pins[step - 1]);
		OCR1A = (uint16_t)(OCR1A + sw_ticks[step - 1]);
	} else {
		PORTD &= (uint8_t)~sw_pins[2];
		frame_start = (uint16_t)(frame_start + FRAME_TICKS);
		TCCR1A = COM1A_SET;
		OCR1A = frame_start;
	}
	step = step == 4 ? 0 : (uint8_t)(step + 1);
}

int main(void)
{
	DDRD |= _BV(PD3) | _BV(PD5) | _BV(PD6);
	DDRB |= _BV(PB1);

	UCSR0A = _BV(U2X0);
	UBRR0H = 0;
	UBRR0L = 16;
	UCSR0C = _BV(UCSZ01) | _BV(UCSZ00);
	UCSR0B = _BV(RXEN0) | _BV(TXEN0) | _BV(RXCIE0);

	TCCR1A = 0;
	TCCR1B = _BV(CS11);
	sei();

	for (;;) {
		if (rx_tail == rx_head)
			continue;
		uint8_t byte = rx_ring[rx_tail];
		rx_tail = (uint8_t)((rx_tail + 1u) % RX_RING);
		while (!(UCSR0A & _BV(UDRE0)))
			;
		UDR0 = byte;
	}
}
